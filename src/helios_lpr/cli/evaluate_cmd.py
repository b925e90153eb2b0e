"""`helios evaluate` (not written yet)."""
