"""`helios train` (not written yet)."""
