"""SQLite storage of a place database: one row per place, metadata in a key/value table.

WAL journal, every write one ``BEGIN IMMEDIATE`` transaction (SQLite's own write lock: one writer
at a time, readers never blocked and never seeing half a write). A place is keyed by (sequence,
stamp_s): adding it again returns the id it already has. A new file is built under a temporary
name and linked into place, so ``PATH`` is either absent or a complete place database (a 0-byte
or foreign file is never ours). Descriptors are float32 blobs; verification clouds are int16
centimetres (+-327 m), zlib-compressed; poses are 16 float64 (row-major 4x4).
"""

from __future__ import annotations

import os
import sqlite3
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

SCHEMA_VERSION = "2"  # 2: robot and sensor columns, unique (sequence, stamp_s)
APPLICATION_ID = 0x484C5044  # "HLPD" in the SQLite header: a helios-lpr place database
BUSY_TIMEOUT_S = 60.0  # how long a writer waits for another one's transaction
_CM_PER_M = 100.0
_REQUIRED = ("id", "sequence", "stamp_s", "descriptor", "pose", "cloud")
_TABLES = (
    "CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)",
    "CREATE TABLE places (id INTEGER PRIMARY KEY AUTOINCREMENT, sequence TEXT NOT NULL, "
    "stamp_s REAL NOT NULL, descriptor BLOB NOT NULL, pose BLOB, cloud BLOB, "
    "robot TEXT NOT NULL DEFAULT '', sensor TEXT NOT NULL DEFAULT '')",
    "CREATE UNIQUE INDEX places_key ON places (sequence, stamp_s)",
)
# (sequence, stamp_s, descriptor, pose, cloud, robot, sensor): what insert_places takes
Row = tuple[str, float, bytes, "bytes | None", "bytes | None", str, str]


class StorageError(OSError):
    """SQLite could not read or write the file (disk full, read-only media, I/O error)."""


@dataclass
class PlaceRows:
    """Places in id order (the index rows): metadata and optionally descriptors."""

    ids: np.ndarray  # (N,) int64
    sequences: list[str]
    stamps_s: np.ndarray  # (N,) float64
    descriptors: np.ndarray | None  # (N, D) float32


# ------------------------------------------------------------------------------ opening files
def create(path: Path, meta: dict[str, str]) -> bool:
    """Create the database at ``path`` with ``meta``; False when a file is already there."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.creating")
    tmp.unlink(missing_ok=True)
    try:
        conn = sqlite3.connect(str(tmp), isolation_level=None)
        try:
            conn.execute(f"PRAGMA application_id = {APPLICATION_ID}")
            conn.execute("PRAGMA journal_mode=WAL")  # persistent: recorded in the header
            with transaction(conn):
                for statement in _TABLES:
                    conn.execute(statement)
                put_meta(conn, {"schema": SCHEMA_VERSION, **meta})
        finally:
            conn.close()
        os.link(tmp, path)  # atomic, and fails when another process created it first
        return True
    except FileExistsError:
        return False
    except sqlite3.Error as exc:
        raise StorageError(f"{path}: cannot create the place database: {exc}") from exc
    finally:
        tmp.unlink(missing_ok=True)


def connect(path: Path, readonly: bool) -> sqlite3.Connection:
    """Open an existing place database; ValueError when the file is not one (nothing written).

    A read-only open of a file in a folder SQLite cannot write (read-only media) opens it as
    immutable: WAL readers need the folder for their ``-shm`` file.
    """
    if not path.is_file():
        raise ValueError(f"{path}: no such place database")
    if path.stat().st_size == 0:
        raise ValueError(f"{path}: an empty file (0 bytes), not a place database; remove it")
    writable = folder_writable(path)
    if not readonly and not writable:
        raise StorageError(
            f"{path}: the folder {path.parent} is not writable (read-only media?); SQLite's WAL "
            "journal needs to write beside the database: copy it to writable storage, or open it "
            "read-only (places query does)"
        )
    uri = f"file:{path.absolute()}?mode=ro" + ("" if writable else "&immutable=1")
    try:
        conn = sqlite3.connect(
            uri if readonly else str(path),
            uri=readonly,
            isolation_level=None,  # explicit transactions only
            timeout=BUSY_TIMEOUT_S,
            check_same_thread=False,  # the service serialises calls itself
        )
    except sqlite3.Error as exc:
        raise StorageError(f"{path}: cannot open: {exc}") from exc
    try:
        check_ours(conn, path)
        if not readonly:
            # WAL + NORMAL: a killed process loses nothing committed
            conn.execute("PRAGMA synchronous=NORMAL")
            upgrade(conn, path)
    except BaseException:
        conn.close()
        raise
    return conn


def folder_writable(path: Path) -> bool:
    return os.access(path.absolute().parent, os.W_OK | os.X_OK)


def check_ours(conn: sqlite3.Connection, path: Path) -> None:
    """ValueError unless ``conn`` is a helios-lpr place database with every column it needs."""
    try:
        tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    except sqlite3.DatabaseError as exc:
        raise ValueError(f"{path}: not a place database (SQLite says: {exc})") from exc
    if not {"meta", "places"} <= tables:
        raise ValueError(
            f"{path}: not a place database (a SQLite file with tables {sorted(tables) or 'none'})"
        )
    if "schema" not in read_meta(conn):
        raise ValueError(f"{path}: not a place database (its meta table has no schema)")
    missing = [c for c in _REQUIRED if c not in columns(conn)]
    if missing:
        raise ValueError(f"{path}: table places has no column {', '.join(missing)}: damaged")


def columns(conn: sqlite3.Connection) -> set[str]:
    return {r[1] for r in conn.execute("PRAGMA table_info(places)")}


def upgrade(conn: sqlite3.Connection, path: Path) -> None:
    """Schema 1 -> 2 (robot, sensor, unique places) in one transaction; ValueError on duplicates."""
    if read_meta(conn)["schema"] == SCHEMA_VERSION:
        return
    with transaction(conn):
        have = columns(conn)
        for name in ("robot", "sensor"):
            if name not in have:
                conn.execute(f"ALTER TABLE places ADD COLUMN {name} TEXT NOT NULL DEFAULT ''")
        try:
            conn.execute("CREATE UNIQUE INDEX places_key ON places (sequence, stamp_s)")
        except sqlite3.IntegrityError as exc:
            raise ValueError(
                f"{path}: places stored twice (same sequence and stamp), written before adds were "
                "idempotent: merge it into a new database to drop the repeats"
            ) from exc
        put_meta(conn, {"schema": SCHEMA_VERSION})


@contextmanager
def errors(path: Path, action: str) -> Iterator[None]:
    """SQLite's operational errors (disk full, read-only, I/O) -> StorageError naming the file."""
    try:
        yield
    except sqlite3.OperationalError as exc:
        hint = " (nothing of this call was stored)" if "full" in str(exc) else ""
        raise StorageError(f"{path}: cannot {action}: {exc}{hint}") from exc
    except sqlite3.DatabaseError as exc:
        raise StorageError(f"{path}: cannot {action}, damaged database: {exc}") from exc


# --------------------------------------------------------------------------------- transactions
class transaction:  # noqa: N801 - used as `with transaction(conn):`
    """BEGIN IMMEDIATE ... COMMIT (the write lock), ROLLBACK on an exception."""

    def __init__(self, conn: sqlite3.Connection) -> None:
        self.conn = conn

    def __enter__(self) -> sqlite3.Connection:
        self.conn.execute("BEGIN IMMEDIATE")
        return self.conn

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.conn.execute("COMMIT")
        elif self.conn.in_transaction:
            self.conn.execute("ROLLBACK")


@contextmanager
def snapshot(conn: sqlite3.Connection) -> Iterator[None]:
    """Reads in one version of the file (a read transaction), or inside the caller's."""
    if conn.in_transaction:
        yield
        return
    conn.execute("BEGIN")
    try:
        yield
    finally:
        conn.execute("COMMIT")


def read_meta(conn: sqlite3.Connection) -> dict[str, str]:
    return dict(conn.execute("SELECT key, value FROM meta").fetchall())


def put_meta(conn: sqlite3.Connection, values: dict[str, str]) -> None:
    """Set meta keys inside the caller's transaction."""
    conn.executemany("INSERT OR REPLACE INTO meta VALUES (?, ?)", list(values.items()))


def write_meta(conn: sqlite3.Connection, values: dict[str, str]) -> None:
    with transaction(conn):
        put_meta(conn, values)


# ----------------------------------------------------------------------------------- encodings
def encode_cloud(points_m: np.ndarray) -> bytes:
    """(M, 3) metres -> zlib(int16 centimetres); points beyond +-327 m are dropped."""
    cm = np.round(np.asarray(points_m, dtype=np.float64)[:, :3] * _CM_PER_M)
    cm = cm[(np.abs(cm) <= np.iinfo(np.int16).max).all(axis=1)]
    return zlib.compress(cm.astype("<i2").tobytes(), 6)


def decode_cloud(blob: bytes) -> np.ndarray:
    """The inverse of `encode_cloud`: (M, 3) float64 metres."""
    cm = np.frombuffer(zlib.decompress(blob), dtype="<i2").reshape(-1, 3)
    return cm.astype(np.float64) / _CM_PER_M


def encode_pose(pose: np.ndarray | None) -> bytes | None:
    if pose is None:
        return None
    pose = np.asarray(pose, dtype="<f8")
    if pose.shape != (4, 4) or not np.isfinite(pose).all():
        raise ValueError(f"pose must be a finite 4x4 matrix, got shape {pose.shape}")
    return pose.tobytes()


def decode_pose(blob: bytes | None) -> np.ndarray | None:
    return None if blob is None else np.frombuffer(blob, dtype="<f8").reshape(4, 4).copy()


def decode_descriptors(blobs: list[bytes], dim: int, ids: np.ndarray, where: str) -> np.ndarray:
    """(N, D) float32 from stored blobs; ValueError naming the places that are not finite."""
    sizes = {len(b) for b in blobs}
    if blobs and sizes != {4 * dim}:
        raise ValueError(f"{where}: descriptors of {sorted(sizes)} bytes, expected {4 * dim}")
    desc = np.frombuffer(b"".join(blobs), dtype="<f4").reshape(len(blobs), dim)
    bad = ~np.isfinite(desc).all(axis=1)
    if bad.any():
        raise ValueError(
            f"{where}: {int(bad.sum())} stored descriptor(s) contain NaN or inf "
            f"(place ids {ids[bad][:5].tolist()})"
        )
    return np.ascontiguousarray(desc, dtype=np.float32)


# -------------------------------------------------------------------------------------- places
def insert_places(conn: sqlite3.Connection, rows: list[Row]) -> tuple[list[int], list[bool]]:
    """Insert inside the caller's write transaction -> (id of each row, whether it is new).

    A row whose (sequence, stamp_s) is already stored (a retried add, a repeated folder, a
    resumed merge) is not inserted again: its existing id comes back.
    """
    ids, new = [], []
    for row in rows:
        # looked up first (under the caller's write lock): an insert that conflicts would still
        # use up an AUTOINCREMENT id and leave a gap
        found = conn.execute(
            "SELECT id FROM places WHERE sequence = ? AND stamp_s = ?", row[:2]
        ).fetchone()
        if found is None:
            cur = conn.execute(
                "INSERT INTO places (sequence, stamp_s, descriptor, pose, cloud, robot, sensor) "
                "VALUES (?, ?, ?, ?, ?, ?, ?)",
                row,
            )
            ids.append(int(cur.lastrowid))
        else:
            ids.append(int(found[0]))
        new.append(found is None)
    return ids, new


def read_places(
    conn: sqlite3.Connection, dim: int, after_id: int = 0, descriptors: bool = True
) -> PlaceRows:
    """Places with an id above ``after_id`` in id order; descriptors checked finite."""
    columns_sql = "id, sequence, stamp_s" + (", descriptor" if descriptors else "")
    rows = conn.execute(
        f"SELECT {columns_sql} FROM places WHERE id > ? ORDER BY id", (after_id,)
    ).fetchall()
    ids = np.array([r[0] for r in rows], dtype=np.int64)
    stamps = np.array([r[2] for r in rows], dtype=np.float64)
    desc = None
    if descriptors:
        desc = decode_descriptors([r[3] for r in rows], dim, ids, "stored places")
    return PlaceRows(ids, [r[1] for r in rows], stamps, desc)


def read_details(
    conn: sqlite3.Connection, place_id: int, with_robot: bool = True
) -> tuple[bytes | None, str, str]:
    """(pose blob, robot, sensor) of one place (schema 1, opened read-only: no robot columns)."""
    extra = "robot, sensor" if with_robot else "'', ''"
    row = conn.execute(f"SELECT pose, {extra} FROM places WHERE id = ?", (place_id,)).fetchone()
    if row is None:
        raise KeyError(f"no place with id {place_id}")
    return row[0], row[1], row[2]


def read_cloud(conn: sqlite3.Connection, place_id: int) -> bytes | None:
    row = conn.execute("SELECT cloud FROM places WHERE id = ?", (place_id,)).fetchone()
    if row is None:
        raise KeyError(f"no place with id {place_id}")
    return row[0]


def iter_places(conn: sqlite3.Connection, batch: int = 1024) -> Iterator[tuple[list, list]]:
    """(ids, rows as insert_places takes them) of every place in id order, ``batch`` at a time."""
    extra = "robot, sensor" if "robot" in columns(conn) else "'', ''"
    last = -1
    while True:
        rows = conn.execute(
            f"SELECT id, sequence, stamp_s, descriptor, pose, cloud, {extra} FROM places "
            "WHERE id > ? ORDER BY id LIMIT ?",
            (last, batch),
        ).fetchall()
        if not rows:
            return
        last = rows[-1][0]
        yield [r[0] for r in rows], [tuple(r[1:]) for r in rows]


def read_positions(conn: sqlite3.Connection, with_robot: bool = True) -> list[tuple]:
    """(id, sequence, stamp_s, robot, sensor, x_m, y_m) of every place stored with a pose."""
    extra = "robot, sensor" if with_robot else "'', ''"
    rows = conn.execute(
        f"SELECT id, sequence, stamp_s, {extra}, pose FROM places "
        "WHERE pose IS NOT NULL ORDER BY id"
    ).fetchall()
    out = []
    for place_id, sequence, stamp_s, robot, sensor, blob in rows:
        pose = decode_pose(blob)
        out.append((place_id, sequence, stamp_s, robot, sensor, pose[0, 3], pose[1, 3]))
    return out
