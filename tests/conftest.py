"""Shared fixtures. Real samples come from ../shared/data/real (or HELIOS_REAL_DATA)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
REAL_DATA = Path(os.environ.get("HELIOS_REAL_DATA", REPO.parent / "shared" / "data" / "real"))


@pytest.fixture
def real_file():
    """Path of a real sample file, or a clean skip when it is absent."""

    def get(relative: str) -> Path:
        path = REAL_DATA / relative
        if not path.is_file():
            pytest.skip(f"real sample {relative} not found under {REAL_DATA}")
        return path

    return get


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)
