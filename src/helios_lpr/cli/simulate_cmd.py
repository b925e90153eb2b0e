"""`helios simulate` (not written yet)."""
