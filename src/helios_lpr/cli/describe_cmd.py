"""`helios describe` (not written yet)."""
