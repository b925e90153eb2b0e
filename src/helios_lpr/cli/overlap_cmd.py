"""`helios overlap` (not written yet)."""
