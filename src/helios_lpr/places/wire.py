"""What `helios serve` and `PlaceClient` exchange: JSON bodies with arrays as base64 bytes.

Every model refuses unknown fields (a request naming a file path, say, is a 422), and arrays carry
their shape and little-endian dtype so nothing is guessed. Shared by the client (pydantic only)
and the service (FastAPI).
"""

from __future__ import annotations

import base64
import binascii
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

MAX_BATCH = 1024  # places per add request
MAX_K = 1000


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Array(_Strict):
    shape: list[int] = Field(max_length=2)
    dtype: Literal["<f4", "<f8"] = "<f4"
    data: str  # base64 of the C-order bytes

    @classmethod
    def of(cls, array: np.ndarray, dtype: str = "<f4") -> Array:
        a = np.ascontiguousarray(array, dtype=dtype)
        return cls(shape=list(a.shape), dtype=dtype, data=base64.b64encode(a.tobytes()).decode())

    def numpy(self) -> np.ndarray:
        """The array; ValueError when the bytes do not fit the shape or are not finite."""
        try:
            raw = base64.b64decode(self.data, validate=True)
        except (binascii.Error, ValueError) as exc:
            raise ValueError(f"array data is not base64: {exc}") from exc
        dtype = np.dtype(self.dtype)
        if any(n < 0 for n in self.shape) or len(raw) != int(np.prod(self.shape)) * dtype.itemsize:
            raise ValueError(f"array of shape {self.shape} ({self.dtype}) has {len(raw)} bytes")
        out = np.frombuffer(raw, dtype=dtype).reshape(self.shape)
        if not np.isfinite(out).all():
            raise ValueError("array contains NaN or inf")
        return out


class PlaceIn(_Strict):
    """One place: a scan (N, 3|4) metres that the service describes, or a descriptor (D,)."""

    sequence: str = Field(min_length=1, max_length=200)
    stamp_s: float = Field(allow_inf_nan=False)
    scan: Array | None = None
    descriptor: Array | None = None
    cloud: Array | None = None  # (M, 3) verification cloud with a descriptor
    pose: list[float] | None = Field(default=None, min_length=16, max_length=16)
    sensor: str = Field(default="", max_length=100)
    keep_cloud: bool = True


class AddRequest(_Strict):
    places: list[PlaceIn] = Field(min_length=1, max_length=MAX_BATCH)


class AddResponse(_Strict):
    ids: list[int]


class QueryRequest(_Strict):
    scan: Array | None = None
    descriptor: Array | None = None
    k: int = Field(default=5, ge=1, le=MAX_K)
    exclude_recent_s: float = Field(default=30.0, ge=0.0)
    sequence: str | None = Field(default=None, max_length=200)
    stamp_s: float | None = Field(default=None, allow_inf_nan=False)
    verify: bool = False
    pose: list[float] | None = Field(default=None, min_length=16, max_length=16)  # for the map


class MatchOut(_Strict):
    id: int
    sequence: str
    stamp_s: float
    distance: float
    score: float | None = None
    relative_pose: list[float] | None = None  # 16 values, row-major 4x4
    pose: list[float] | None = None
    robot: str = ""
    sensor: str = ""


class QueryResponse(_Strict):
    matches: list[MatchOut]


class Info(_Strict):
    method: str
    identity: str
    dim: int | None
    places: int
    robot: str  # who asks
    scope: str


class Stamps(_Strict):
    sequences: list[str]
    stamps_s: list[float]


class MapPlace(_Strict):
    id: int
    sequence: str
    stamp_s: float
    robot: str
    sensor: str
    x: float
    y: float


class MapCandidate(_Strict):
    id: int
    distance: float
    score: float | None


class MapQuery(_Strict):
    robot: str
    sequence: str | None
    x: float
    y: float
    candidates: list[MapCandidate]


class MapData(_Strict):
    places: list[MapPlace]
    queries: list[MapQuery]
