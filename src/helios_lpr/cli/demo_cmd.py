"""`helios demo` (not written yet)."""
