"""A restricted unpickler for the benchmark's ``.pickle`` test sets and training tuples.

Those files hold only dicts, lists, strings and numbers, so the unpickler refuses every global
except the builtin containers and scalars: a pickle naming any other callable (``os.system``, a
class, ...) raises `UnsafePickleError` before anything is called. Our own files use ``.npz``/CSV
instead.
"""

from __future__ import annotations

import io
import pickle
from pathlib import Path
from typing import Any

import numpy as np

# dict, list, tuple, str, int, float are built by opcodes; these globals appear for sets and old
# protocols.
_ALLOWED_BUILTINS = {"dict", "list", "str", "int", "float", "tuple", "set", "frozenset", "bool"}
_BUILTIN_MODULES = {"builtins", "__builtin__"}
_NUMPY_SCALAR = {("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar")}


class UnsafePickleError(ValueError):
    """A pickle that refers to something other than builtin containers and scalars."""


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, file: io.BufferedIOBase, source: str, allow_numpy_scalars: bool) -> None:
        super().__init__(file)
        self.source = source
        self.allow_numpy_scalars = allow_numpy_scalars

    def find_class(self, module: str, name: str) -> Any:
        if module in _BUILTIN_MODULES and name in _ALLOWED_BUILTINS:
            return getattr(__import__("builtins"), name)
        if self.allow_numpy_scalars and (module, name) in _NUMPY_SCALAR:
            return _numpy_scalar
        if self.allow_numpy_scalars and (module, name) == ("numpy", "dtype"):
            return _numpy_dtype
        if self.allow_numpy_scalars and (module, name) == ("_codecs", "encode"):
            return _latin1_bytes  # protocols 0-2 spell the scalar's bytes this way
        raise UnsafePickleError(f"{self.source}: refusing to load global {module}.{name}")


def _numpy_dtype(spec: str, align: bool = False, copy: bool = True) -> np.dtype:
    dtype = np.dtype(spec)
    if dtype.kind not in "biufc?" or dtype.fields is not None:
        raise UnsafePickleError(f"refusing numpy dtype {spec!r}: only plain numeric scalars")
    return dtype


def _latin1_bytes(text: str, encoding: str = "latin1") -> bytes:
    if not isinstance(text, str) or encoding != "latin1":
        raise UnsafePickleError("only latin1 byte strings are accepted")
    return text.encode("latin1")


def _numpy_scalar(dtype: np.dtype, data: bytes) -> int | float | complex | bool:
    # A numpy scalar becomes the equivalent Python number; no numpy object survives the load.
    if (
        not isinstance(dtype, np.dtype)
        or not isinstance(data, bytes)
        or len(data) != dtype.itemsize
    ):
        raise UnsafePickleError("malformed numpy scalar")
    return np.frombuffer(data, dtype=dtype)[0].item()


def load_pickle(path: str | Path, allow_numpy_scalars: bool = False) -> Any:
    """Load a pickle holding only dict, list, tuple, set, str, int, float, bool and None.

    ``allow_numpy_scalars`` also accepts numpy numeric scalars (pandas rows pickled as
    ``np.float64``), returned as Python numbers. Raises UnsafePickleError for any other global and
    ValueError naming the file for a corrupt or truncated pickle.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as error:
        raise ValueError(f"{path}: cannot read ({error})") from None
    try:
        return _RestrictedUnpickler(io.BytesIO(data), str(path), allow_numpy_scalars).load()
    except UnsafePickleError:
        raise
    except Exception as error:  # corrupt data can raise almost anything inside pickle
        raise ValueError(
            f"{path}: not a readable pickle ({type(error).__name__}: {error})"
        ) from None


def safe_load_pickle(path: str | Path) -> Any:
    """`load_pickle` allowing numpy numeric scalars (the benchmark pickles store pandas values)."""
    return load_pickle(path, allow_numpy_scalars=True)
