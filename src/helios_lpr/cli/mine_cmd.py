"""`helios mine` (not written yet)."""
