"""Models (sparse backbone, HeLiOS, baselines). Light: only the registry is imported here."""

from __future__ import annotations

from helios_lpr.model.registry import MODELS, build_model, list_models

__all__ = ["MODELS", "build_model", "list_models"]
