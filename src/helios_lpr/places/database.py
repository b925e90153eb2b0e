"""A persistent place database for loop closure: describe, store, retrieve, verify.

scan (metres) -> `helios_lpr.inference.describe` (or a handcrafted method) -> SQLite row + index
-> nearest places (excluding the robot's own recent scans) -> optional GICP verification and
re-ranking with the relative pose.

Files: ``PATH`` (SQLite, WAL) holds everything (`storage`); ``PATH.faiss`` is the faiss index
that a writing handle saves at `close`, trusted on open only when its SHA-256, row count and last
id match those recorded in SQLite (a torn or stale file is rebuilt from the stored descriptors).
Several processes may write one database at once: each write is one SQLite write transaction that
first catches up with the places others added, and a place (sequence, stamp_s) is stored once.
A handle reads metadata, rows and index in one snapshot and catches up before each query.
"""

from __future__ import annotations

import contextlib
import hashlib
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from helios_lpr.places import storage
from helios_lpr.places.index import PlaceIndex
from helios_lpr.places.methods import PlaceMethod, load_method
from helios_lpr.places.vectors import FaissStore, open_store
from helios_lpr.places.verify import VerifyConfig


@dataclass(frozen=True)
class Match:
    """A retrieved place; ``score`` and ``relative_pose`` (4x4 T_candidate_query) when verified."""

    id: int
    sequence: str
    stamp_s: float
    distance: float  # descriptor distance (squared L2, or the method's own)
    score: float | None = None  # fitness after registration in [0, 1]
    relative_pose: np.ndarray | None = None
    pose: np.ndarray | None = None  # the place's stored 4x4 pose (sensor -> world), if given
    robot: str = ""  # who added it (the service: the token's robot)
    sensor: str = ""  # the sensor model that scanned it


def is_url(path: str | Path) -> bool:
    return str(path).startswith(("http://", "https://"))


class PlaceDatabase:
    """Places of one method in SQLite + an in-memory index; use `PlaceDatabase.open`."""

    def __init__(
        self,
        path: Path,
        conn: Any,
        method: PlaceMethod,
        verify: VerifyConfig,
        readonly: bool,
        index: str = "faiss",
    ) -> None:
        self.path, self._conn, self.method, self.verify_config = path, conn, method, verify
        self.readonly, self.index_spec = readonly, index
        self._with_robot = "robot" in storage.columns(conn)  # False: schema 1 opened read-only
        self._index: PlaceIndex | None = None  # None until the first place fixes the dimension
        self._index_fresh = False  # True when PATH.faiss already holds exactly this index
        self._load()

    # ---------------------------------------------------------------------------------- opening
    @classmethod
    def open(
        cls,
        path: str | Path,
        method: str | None = "helios-s",
        weights: str | Path | None = None,
        verify_config: VerifyConfig | None = None,
        readonly: bool = False,
        token: str | None = None,
        index: str = "faiss",
    ) -> Any:
        """Create or reopen the database at ``path`` (a SQLite file), or connect to a service.

        ``method``: a model name (``helios-s``, ...) or ``solid`` / ``scancontext``, recorded when
        the file is created; ``None`` reopens with the recorded method and weights (and never
        creates). A reopen with another method or other weights than the recorded ones raises
        ValueError. ``readonly``: never write (queries only). ``path`` ``http://HOST:PORT``: a
        `PlaceClient` of a running ``helios serve`` with the same methods (``token`` required).
        ``index``: where descriptors are searched, ``faiss`` (in memory, PATH.faiss) or
        ``milvus:URI`` (a milvus-lite file or a Milvus server; `vectors`).
        """
        if is_url(path):
            from helios_lpr.places.client import PlaceClient

            return PlaceClient(str(path), token=token)
        if index != "faiss" and not index.startswith("milvus:"):
            raise ValueError(f"unknown descriptor index {index!r}: faiss or milvus:URI")
        path = Path(path)
        created = None
        if method is not None and not readonly and not path.exists():
            created = load_method(method, weights)  # a refused method leaves no file behind
            if not storage.create(path, _method_meta(created, weights)):
                created = None  # another process created it first: check what it recorded
        conn = storage.connect(path, readonly)
        try:
            meta = storage.read_meta(conn)
            place_method = _checked_method(path, meta, method, weights, created)
            verify = verify_config or VerifyConfig()
            return cls(path, conn, place_method, verify, readonly, index)
        except BaseException:
            conn.close()
            raise

    def __len__(self) -> int:
        return 0 if self._index is None else len(self._index)

    @property
    def dim(self) -> int | None:
        return None if self._index is None else self._index.dim

    def known_stamps(self) -> set[tuple[str, float]]:
        """(sequence, stamp_s) of every place: lets a stopped bulk add skip what it already did."""
        self.refresh()
        if self._index is None:
            return set()
        return set(zip(self._index.sequences, self._index.stamps_s.tolist(), strict=True))

    @property
    def ids(self) -> np.ndarray:
        """(N,) int64 ids of the places, in the order they were added."""
        return np.zeros(0, np.int64) if self._index is None else self._index.ids.copy()

    def __enter__(self) -> PlaceDatabase:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def index_path(self) -> Path:
        return self.path.with_name(self.path.name + ".faiss")

    # ----------------------------------------------------------------------------------- adding
    def add(
        self,
        scan_m: np.ndarray,
        stamp_s: float,
        sequence: str,
        pose: np.ndarray | None = None,
        keep_cloud: bool = True,
        robot: str = "",
        sensor: str = "",
    ) -> int:
        """Describe one scan ((N, 3|4) metres, sensor frame) and store it; returns its id.

        ``keep_cloud`` stores the downsampled cloud that `query(verify=True)` registers against.
        A place already stored (same sequence and stamp) is not stored again: its id comes back.
        """
        from helios_lpr.places.verify import prepare_cloud

        self._check_writable()
        descriptor = self.method.describe([np.asarray(scan_m)])  # (1, D)
        cloud = prepare_cloud(scan_m, self.verify_config) if keep_cloud else None
        poses = None if pose is None else [pose]
        return self.add_descriptors(
            descriptor, [stamp_s], [sequence], poses, [cloud], robot=robot, sensor=sensor
        )[0]

    def add_descriptors(
        self,
        descriptors: np.ndarray,
        stamps_s: Sequence[float],
        sequences: Sequence[str],
        poses: Sequence[np.ndarray | None] | None = None,
        clouds_m: Sequence[np.ndarray | None] | None = None,
        robot: str = "",
        sensor: str = "",
    ) -> list[int]:
        """Store (B, D) precomputed descriptors (of this database's method) in one transaction.

        ``clouds_m``: (M, 3) clouds in metres for verification, as `verify.prepare_cloud` makes
        them (None = no verification for that place). Returns each place's id (an existing one
        for a place already stored).
        """
        from helios_lpr.evaluation.retrieval import check_descriptors

        self._check_writable()
        desc = check_descriptors(descriptors, f"{self.path}: descriptors")
        n = len(desc)
        poses = list(poses) if poses is not None else [None] * n
        clouds = list(clouds_m) if clouds_m is not None else [None] * n
        if not (len(stamps_s) == len(sequences) == len(poses) == len(clouds) == n):
            raise ValueError(
                f"{self.path}: {n} descriptors but {len(stamps_s)} stamps, {len(sequences)} "
                f"sequences, {len(poses)} poses, {len(clouds)} clouds"
            )
        stamps = np.asarray(stamps_s, dtype=np.float64)
        if not np.isfinite(stamps).all():
            raise ValueError(f"{self.path}: stamps must be finite seconds, got {stamps_s}")
        rows = [
            (
                str(seq),
                float(stamp),
                d.astype("<f4").tobytes(),
                storage.encode_pose(pose),
                None if cloud is None else storage.encode_cloud(cloud),
                str(robot),
                str(sensor),
            )
            for seq, stamp, d, pose, cloud in zip(
                sequences, stamps, desc, poses, clouds, strict=True
            )
        ]
        return self._store([(rows, desc)], "add places to")

    def merge(self, other: PlaceDatabase, batch: int = 1024) -> list[int]:
        """Copy every place of ``other`` (same method and weights) in; returns their ids here.

        One transaction (a killed merge leaves nothing; a retry does it all), and places already
        here (same sequence and stamp) are kept once. Without such repeats the result equals a
        database built from this one's places, then the other's, in order.
        """
        if other is self or other.path.resolve() == self.path.resolve():
            raise ValueError(f"{self.path}: cannot merge a database into itself")
        if other.method.identity != self.method.identity:
            raise ValueError(
                f"cannot merge {other.path} ({other.method.identity}) into {self.path} "
                f"({self.method.identity}): built with other methods or weights"
            )

        def batches() -> Iterable[tuple[list, np.ndarray]]:
            with storage.snapshot(other._conn):
                for ids, rows in storage.iter_places(other._conn, batch):
                    blobs = [r[2] for r in rows]
                    where = str(other.path)
                    desc = storage.decode_descriptors(
                        blobs, len(blobs[0]) // 4, np.array(ids), where
                    )
                    yield rows, desc

        return self._store(batches(), f"merge {other.path} into")

    def _store(self, batches: Iterable[tuple[list, np.ndarray]], action: str) -> list[int]:
        """Insert batches of (rows, (B, D) descriptors) in one write transaction -> ids per row."""
        self._check_writable()
        ids: list[int] = []
        try:
            with storage.errors(self.path, action), storage.transaction(self._conn):
                self.refresh()  # others' places first: they precede ours in id order
                for rows, desc in batches:
                    index = self._index_of_dim(desc.shape[1])
                    got, new = storage.insert_places(self._conn, rows)
                    keep = np.flatnonzero(new)
                    index.append(
                        np.asarray(got, np.int64)[keep],
                        [rows[i][0] for i in keep],
                        [rows[i][1] for i in keep],
                        desc[keep],
                    )
                    ids += got
        except BaseException:
            self._close_index()  # drop the rolled-back places
            with contextlib.suppress(Exception):
                self._load()
            raise
        self._index_fresh = False
        return ids

    def _check_writable(self) -> None:
        if self.readonly:
            raise ValueError(f"{self.path}: opened read-only; cannot add places")

    def _index_of_dim(self, dim: int) -> PlaceIndex:
        """The index (made, and the dimension recorded, by the first place) for ``dim`` values."""
        if self._index is None:
            storage.put_meta(self._conn, {"dim": str(dim)})  # inside the caller's transaction
            self._index = PlaceIndex(dim, self.method.search, self._vector_store(dim)[0])
        elif dim != self._index.dim:
            raise ValueError(
                f"{self.path}: descriptors of {dim} values, the database has {self._index.dim}"
            )
        return self._index

    # ---------------------------------------------------------------------------------- reading
    def _load(self) -> None:
        """Metadata, rows and index in one snapshot of the file."""
        self._close_index()
        with storage.errors(self.path, "read"), storage.snapshot(self._conn):
            meta = storage.read_meta(self._conn)
            if "dim" not in meta:
                return
            dim = int(meta["dim"])
            rows = storage.read_places(self._conn, dim, descriptors=False)
            store, covered = self._vector_store(dim, meta, rows.ids)
            index = PlaceIndex(dim, self.method.search, store)
            index.add_places(rows.ids, rows.sequences, rows.stamps_s)
            after = int(rows.ids[covered - 1]) if covered else 0
            rest = storage.read_places(self._conn, dim, after)
            index.add_vectors(rest.descriptors, rest.ids)
        self._index, self._index_fresh = index, covered == len(rows.ids)

    def _close_index(self) -> None:
        if self._index is not None:
            self._index.close()
        self._index, self._index_fresh = None, False

    def _vector_store(
        self, dim: int, meta: dict[str, str] | None = None, ids: np.ndarray | None = None
    ):
        """(vector store, how many of the places ``ids`` it already holds) for this database."""
        if self.method.search is not None:
            return None, 0
        if self.index_spec != "faiss":  # Milvus: one collection per database file
            where = hashlib.sha1(str(self.path.resolve()).encode()).hexdigest()[:10]
            store = open_store(self.index_spec, dim, f"{self.path.stem}_{where}")
            return store, store.keep_rows(np.zeros(0, np.int64) if ids is None else ids)
        vectors, covered = (None, 0) if ids is None else self._trusted_index_file(meta, ids, dim)
        return FaissStore(dim, vectors), covered

    def _trusted_index_file(self, meta: dict[str, str], ids: np.ndarray, dim: int):
        """(faiss index, rows it covers) from PATH.faiss when it is this database's, else (None, 0).

        The file may cover the first places only (others added since it was written).
        """
        count = int(meta.get("index_count", "0"))
        if not 0 < count <= len(ids) or meta.get("index_last_id") != str(int(ids[count - 1])):
            return None, 0
        try:
            data = self.index_path.read_bytes()  # hashed and parsed from the same bytes
        except OSError:
            return None, 0
        if hashlib.sha256(data).hexdigest() != meta.get("index_sha256"):
            return None, 0
        vectors = FaissStore.deserialize(data)
        return (vectors, count) if (vectors.ntotal, vectors.d) == (count, dim) else (None, 0)

    def refresh(self) -> int:
        """Catch up with the places other processes stored since; returns how many arrived."""
        if self._index is None:
            self._load()
            return len(self)
        with storage.errors(self.path, "read"):
            rows = storage.read_places(self._conn, self._index.dim, self._index.last_id)
        if len(rows.ids):
            self._index.append(rows.ids, rows.sequences, rows.stamps_s, rows.descriptors)
            self._index_fresh = False
        return len(rows.ids)

    # --------------------------------------------------------------------------------- querying
    def query(
        self,
        scan_m: np.ndarray,
        k: int = 5,
        exclude_recent_s: float = 30.0,
        sequence: str | None = None,
        verify: bool = False,
        stamp_s: float | None = None,
    ) -> list[Match]:
        """The k nearest places of a scan ((N, 3|4) metres), nearest first.

        ``sequence``: the query's own sequence; its places from the last ``exclude_recent_s``
        before ``stamp_s`` (default: that sequence's newest place) on are left out, so a robot does
        not close a loop with where it just was. ``verify``: register the scan to each candidate
        (places stored without a cloud get score 0) and return them by fitness, best first.
        """
        check_query(k, exclude_recent_s)
        descriptor = self.method.describe([np.asarray(scan_m)])[0]
        matches = self.query_descriptor(descriptor, k, exclude_recent_s, sequence, stamp_s)
        if verify and matches:
            from helios_lpr.places.verify import prepare_cloud

            matches = self.verified(prepare_cloud(scan_m, self.verify_config), matches)
        return matches

    def query_descriptor(
        self,
        descriptor: np.ndarray,
        k: int = 5,
        exclude_recent_s: float = 30.0,
        sequence: str | None = None,
        stamp_s: float | None = None,
    ) -> list[Match]:
        """`query` for a precomputed (D,) descriptor (no verification)."""
        check_query(k, exclude_recent_s)
        self.refresh()
        if len(self) == 0:
            return []
        query = np.asarray(descriptor, dtype=np.float32).reshape(1, -1)
        if query.shape[1] != self.dim:
            raise ValueError(
                f"{self.path}: query descriptor has {query.shape[1]} values, database {self.dim}"
            )
        if not np.isfinite(query).all():
            raise ValueError(f"{self.path}: the query descriptor contains NaN or inf")
        excluded = self._index.excluded_rows(exclude_recent_s, sequence, stamp_s)
        rows, distances = self._index.search(query, k, excluded)
        pairs = zip(rows, distances, strict=True)
        return [self._match(int(r), float(d)) for r, d in pairs if r >= 0]

    def _match(self, row: int, distance: float) -> Match:
        index = self._index
        place_id = int(index.ids[row])
        pose, robot, sensor = storage.read_details(self._conn, place_id, self._with_robot)
        return Match(
            place_id,
            index.sequences[row],
            float(index.stamps_s[row]),
            distance,
            pose=storage.decode_pose(pose),
            robot=robot,
            sensor=sensor,
        )

    def verified(
        self,
        query_cloud: np.ndarray,
        matches: list[Match],
        clouds: list[np.ndarray | None] | None = None,
    ) -> list[Match]:
        """Register a prepared query cloud ((M, 3) metres) to each match; best fitness first.

        ``clouds``: the matches' stored clouds, read beforehand (the service reads them under its
        lock and registers outside it); None reads them here.
        """
        from dataclasses import replace

        from helios_lpr.places.verify import PreparedCloud, register, rerank_order

        clouds = [self.cloud(m.id) for m in matches] if clouds is None else clouds
        source = PreparedCloud(query_cloud, self.verify_config)
        out = []
        for m, cloud in zip(matches, clouds, strict=True):
            if cloud is None:
                out.append(replace(m, score=0.0))
                continue
            reg = register(source, PreparedCloud(cloud, self.verify_config), self.verify_config)
            out.append(replace(m, score=reg.score, relative_pose=reg.relative_pose))
        order = rerank_order(np.array([m.score for m in out]), np.array([m.distance for m in out]))
        return [out[i] for i in order]

    def positions(self) -> list[tuple]:
        """(id, sequence, stamp_s, robot, sensor, x_m, y_m) of every place stored with a pose."""
        with storage.errors(self.path, "read"):
            return storage.read_positions(self._conn, self._with_robot)

    def cloud(self, place_id: int) -> np.ndarray | None:
        """The stored verification cloud ((M, 3) metres) of a place, or None."""
        blob = storage.read_cloud(self._conn, place_id)
        return None if blob is None else storage.decode_cloud(blob)

    # ------------------------------------------------------------------------------ the index
    def save_index(self) -> None:
        """Write PATH.faiss atomically and record its hash (done by `close` of a writing handle).

        Under the write lock, after catching up: the file covers every place stored then.
        """
        if self.readonly or self.method.search is not None or self._index_fresh:
            return
        from helios_lpr.atomic import atomic_path

        with storage.errors(self.path, "write the index of"), storage.transaction(self._conn):
            self.refresh()
            data = None if self._index is None else self._index.serialize()
            if data is None:
                return  # no place yet, or a store that keeps itself (Milvus)
            with atomic_path(self.index_path) as tmp:  # a reader never sees half an index file
                tmp.write_bytes(data)
            storage.put_meta(
                self._conn,
                {
                    "index_count": str(len(self._index)),
                    "index_last_id": str(self._index.last_id),
                    "index_sha256": hashlib.sha256(data).hexdigest(),
                },
            )
        self._index_fresh = True

    def close(self) -> None:
        """Write the index file (writing handles) and close SQLite (idempotent)."""
        if self._conn is None:
            return
        try:
            self.save_index()
        finally:
            self._close_index()
            self._conn.close()
            self._conn = None


def check_query(k: int, exclude_recent_s: float) -> None:
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    if math.isnan(exclude_recent_s) or exclude_recent_s < 0:
        raise ValueError(
            f"exclude_recent_s must be >= 0 seconds (inf: none), got {exclude_recent_s}"
        )


def _method_meta(method: PlaceMethod, weights: str | Path | None) -> dict[str, str]:
    return {
        "method": method.name,
        "identity": method.identity,
        "weights": "" if weights is None else str(weights),
    }


def _checked_method(
    path: Path,
    meta: dict[str, str],
    method: str | None,
    weights: str | Path | None,
    loaded: PlaceMethod | None = None,
) -> PlaceMethod:
    """The method to open ``path`` with; refuses one that differs from the recorded one.

    ``loaded``: the method this process just created the file with (not loaded twice).
    """
    recorded = meta.get("method")
    if recorded is None:
        raise ValueError(f"{path}: not a place database (no method recorded)")
    if method is None:
        method = recorded
        if weights is None and meta.get("weights"):
            weights = meta["weights"]
    if method != recorded:
        raise ValueError(
            f"{path}: the database was built with method {recorded!r}; cannot open it with "
            f"{method!r} (descriptors of different methods are not comparable)"
        )
    place_method = loaded or load_method(method, weights)
    if place_method.identity != meta.get("identity"):
        raise ValueError(
            f"{path}: the database was built with {meta.get('identity')!r}; "
            f"these weights give {place_method.identity!r}"
        )
    return place_method
