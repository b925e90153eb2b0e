"""Weights-only export: moved to ``helios_lpr.model.checkpoint`` (re-exported here for the old
import path)."""

from helios_lpr.model.checkpoint import checkpoint_in, export_weights  # noqa: F401
