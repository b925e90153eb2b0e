"""Overlap matrix files: our compact ``.npz`` and the benchmark's whitespace text matrix.

``.npz`` (``np.load(allow_pickle=False)``), format ``helios-overlap-v1``:
    format      0-d str   "helios-overlap-v1"
    data        (nnz,) float32   CSR values (only non-zero overlaps; the diagonal 1 is stored)
    indices     (nnz,) int32/64  CSR column (database) indices, sorted within a row
    indptr      (N + 1,) int64   CSR row (query) pointers
    names       (S,) str         folder names in global order
    counts      (S,) int64       scans per folder
    place       0-d str
    voxel_m, tau_m, gate_m  0-d float64 (NaN when unknown)
    shard       (2,) int64       (i, n): rows of shard i of n are filled; (0, 1) = complete

Text (``.txt``): N lines of N whitespace-separated floats, row = query, column = database
(PROTOCOL.md 1.4); written with 5 significant digits like the authors' tool. Both directions stream
one row at a time: the 3-9 GB text of a real location is never held in memory, only its non-zero
entries as float32.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from helios_lpr.overlap.matrix import OverlapMatrix
from helios_lpr.types import Location

FORMAT = "helios-overlap-v1"


def save_overlap(path: str | Path, om: OverlapMatrix) -> Path:
    """Write ``om`` to ``path``: ``.npz`` (compact, compressed) or ``.txt`` (benchmark text, see
    export_text)."""
    path = Path(path)
    if path.suffix == ".txt":
        return export_text(om, path)
    if path.suffix != ".npz":
        raise ValueError(f"{path}: overlap files are .npz (ours) or .txt (benchmark text)")
    path.parent.mkdir(parents=True, exist_ok=True)
    m = om.matrix.tocsr()
    np.savez_compressed(
        path,
        format=np.array(FORMAT),
        data=m.data.astype(np.float32),
        indices=m.indices,
        indptr=m.indptr.astype(np.int64),
        names=np.array(om.names, dtype=str),
        counts=np.array(om.counts, dtype=np.int64),
        place=np.array(om.place),
        voxel_m=np.float64(om.voxel_m),
        tau_m=np.float64(om.tau_m),
        gate_m=np.float64(om.gate_m),
        shard=np.array(om.shard, dtype=np.int64),
    )
    return path


def load_overlap(
    path: str | Path, location: Location | None = None, progress: bool = False
) -> OverlapMatrix:
    """Read an overlap file chosen by suffix: our ``.npz`` or the benchmark's ``.txt``.

    ``location`` (required for ``.txt``, which carries no folder names; optional for ``.npz``) gives
    the folders the matrix must cover; a matrix of another size raises ValueError naming the file
    and folders.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: overlap file not found")
    if path.suffix == ".txt":
        if location is None:
            raise ValueError(
                f"{path}: a text matrix has no folder names; pass the location it belongs to"
            )
        return import_text(path, location, progress)
    if path.suffix != ".npz":
        raise ValueError(f"{path}: overlap files are .npz (ours) or .txt (benchmark text)")
    om = _load_npz(path)
    if location is not None:
        check_covers(om, location, path)
    return om


def _load_npz(path: Path) -> OverlapMatrix:
    try:
        with np.load(path, allow_pickle=False) as f:
            if "format" not in f or str(f["format"]) != FORMAT:
                raise ValueError(f"{path}: not a {FORMAT} file (keys {sorted(f.files)})")
            counts = [int(c) for c in f["counts"]]
            n = int(sum(counts))
            matrix = sp.csr_matrix((f["data"], f["indices"], f["indptr"]), shape=(n, n))
            return OverlapMatrix(
                matrix,
                [str(s) for s in f["names"]],
                counts,
                str(f["place"]),
                float(f["voxel_m"]),
                float(f["tau_m"]),
                float(f["gate_m"]),
                tuple(int(v) for v in f["shard"]),
            )
    except (OSError, KeyError, EOFError) as exc:
        raise ValueError(f"{path}: cannot read overlap file: {exc}") from exc


def check_covers(
    om: OverlapMatrix, location: Location, path: str | Path = "overlap matrix"
) -> None:
    """Raise unless ``om`` has exactly the folders and scan counts of ``location`` (NETWORK.md bug
    10)."""
    counts = [len(s) for s in location.sequences]
    if om.names != location.names or om.counts != counts:
        diff = [
            f"{a}:{b} vs {c}:{d}"
            for a, b, c, d in zip(om.names, om.counts, location.names, counts, strict=False)
            if (a, b) != (c, d)
        ]
        roots = sorted({str(s.root.parent) for s in location.sequences if s.root is not None})
        raise ValueError(
            f"{path}: covers {len(om.names)} folders / {len(om)} scans, but "
            f"{', '.join(roots) or 'the data'} "
            f"has {len(location.names)} folders / {len(location)} scans for {location.place}"
            + (
                f" (first differences: {diff[:3]})"
                if diff
                else f" ({om.names} vs {location.names})"
            )
        )


def export_text(om: OverlapMatrix, path: str | Path, progress: bool = False) -> Path:
    """The benchmark's dense text matrix, one row per line, ``%.5g`` values, streamed row by row."""
    from tqdm import tqdm

    path = Path(path)
    if om.shard != (0, 1):
        raise ValueError(
            f"{path}: shard {om.shard[0]}/{om.shard[1]} is partial; merge the shards first"
        )
    path.parent.mkdir(parents=True, exist_ok=True)
    m = om.matrix.tocsr()
    n = len(om)
    with path.open("w") as f:
        for i in tqdm(range(n), desc="export", unit="row", disable=not progress):
            cells = ["0"] * n
            lo, hi = m.indptr[i], m.indptr[i + 1]
            for j, v in zip(m.indices[lo:hi].tolist(), m.data[lo:hi].tolist(), strict=False):
                cells[j] = f"{v:.5g}"
            f.write(" ".join(cells))
            f.write("\n")
    return path


def import_text(path: str | Path, location: Location, progress: bool = False) -> OverlapMatrix:
    """Stream a benchmark text matrix into sparse float32; every row must have N = len(location)
    values."""
    from tqdm import tqdm

    path = Path(path)
    n = len(location)
    where = f"{path} (folders {', '.join(location.names)}: {n} scans)"
    cols, vals, indptr = [], [], [0]
    with path.open() as f, tqdm(total=n, desc="import", unit="row", disable=not progress) as bar:
        for line_no, line in enumerate(f, start=1):
            if not line.strip():
                continue
            if len(indptr) > n:
                raise ValueError(f"{where}: more than {n} rows (row {line_no})")
            row = _parse_row(line, path, line_no)
            if len(row) != n:
                raise ValueError(f"{where}: row {line_no} has {len(row)} values, expected {n}")
            nz = np.flatnonzero(row)
            cols.append(nz)
            vals.append(row[nz].astype(np.float32))
            indptr.append(indptr[-1] + len(nz))
            bar.update(1)
    if len(indptr) - 1 != n:
        raise ValueError(f"{where}: {len(indptr) - 1} rows, expected {n}")
    matrix = sp.csr_matrix(
        (np.concatenate(vals), np.concatenate(cols), np.asarray(indptr, dtype=np.int64)),
        shape=(n, n),
    )
    return OverlapMatrix(
        matrix, location.names, [len(s) for s in location.sequences], location.place
    )


def _parse_row(line: str, path: Path, line_no: int) -> np.ndarray:
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)  # numpy reports unparsable text this way
        try:
            row = np.fromstring(line, dtype=np.float64, sep=" ")
        except (ValueError, DeprecationWarning) as exc:
            raise ValueError(f"{path}: row {line_no} is not whitespace-separated numbers") from exc
    if not np.all(np.isfinite(row)):
        raise ValueError(f"{path}: row {line_no} contains NaN/inf")
    return row
