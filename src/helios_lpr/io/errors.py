"""Errors raised by the readers and writers."""

from __future__ import annotations


class ScanFormatError(ValueError):
    """A scan file that cannot be read as the requested format (the message names file and why)."""
