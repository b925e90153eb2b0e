"""`PlaceDatabase.open("http://HOST:PORT", token=...)`: the file database's methods over HTTP.

Code written for a file runs against `helios serve` unchanged: add, add_descriptors, query,
query_descriptor, merge, known_stamps, len, close. Refusals come back as the file database's
exceptions: PermissionError (401 / 403), ValueError (422, 413), OSError (503 and transport errors).
A timed-out or dropped add may be retried: adds are idempotent on (sequence, stamp_s).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from helios_lpr.places import wire
from helios_lpr.places.database import Match


@dataclass(frozen=True)
class RemoteMethod:
    """What the service describes with (the file database's `method`, without the describer)."""

    name: str
    identity: str


class PlaceClient:
    """A client of one `helios serve`; raises PermissionError at open for a missing/wrong token."""

    def __init__(self, url: str, token: str | None, timeout_s: float = 60.0) -> None:
        import httpx

        self.url = url.rstrip("/")
        self.path = self.url  # as the file database's attribute, for messages
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self._http = httpx.Client(base_url=self.url, headers=headers, timeout=timeout_s)
        try:
            self.info = wire.Info.model_validate(self._call("GET", "/v1/info"))
        except BaseException:
            self._http.close()
            raise
        self.method = RemoteMethod(self.info.method, self.info.identity)

    # ---------------------------------------------------------------------------- transport
    def _call(self, verb: str, route: str, body: Any = None) -> Any:
        import httpx

        try:
            response = self._http.request(verb, route, json=body)
        except httpx.HTTPError as exc:
            raise OSError(f"{self.url}{route}: {exc}") from exc
        if response.status_code == 200:
            return response.json()
        detail = _detail(response)
        message = f"{self.url}{route}: {response.status_code} {detail}"
        if response.status_code in (401, 403):
            raise PermissionError(message)
        if response.status_code in (400, 404, 413, 422):
            raise ValueError(message)
        raise OSError(message)

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> PlaceClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------------------ reading
    def __len__(self) -> int:
        return int(self._call("GET", "/v1/info")["places"])

    @property
    def dim(self) -> int | None:
        return self._call("GET", "/v1/info")["dim"]

    def refresh(self) -> int:
        return 0  # the service always answers from its current places

    def known_stamps(self) -> set[tuple[str, float]]:
        got = wire.Stamps.model_validate(self._call("GET", "/v1/stamps"))
        return set(zip(got.sequences, got.stamps_s, strict=True))

    def query(
        self,
        scan_m: np.ndarray,
        k: int = 5,
        exclude_recent_s: float = 30.0,
        sequence: str | None = None,
        verify: bool = False,
        stamp_s: float | None = None,
        pose: np.ndarray | None = None,
    ) -> list[Match]:
        """As `PlaceDatabase.query`: the service describes (and verifies) the scan.

        ``pose`` (4x4, optional): where the query was made, for the service's map page.
        """
        return self._query(
            {"scan": _scan(scan_m), "pose": _pose(pose)},
            k,
            exclude_recent_s,
            sequence,
            stamp_s,
            verify,
        )

    def query_descriptor(
        self,
        descriptor: np.ndarray,
        k: int = 5,
        exclude_recent_s: float = 30.0,
        sequence: str | None = None,
        stamp_s: float | None = None,
    ) -> list[Match]:
        array = wire.Array.of(np.asarray(descriptor).reshape(-1))
        return self._query({"descriptor": array}, k, exclude_recent_s, sequence, stamp_s, False)

    def _query(self, what: dict, k, exclude_recent_s, sequence, stamp_s, verify) -> list[Match]:
        from helios_lpr.places.database import check_query

        check_query(k, exclude_recent_s)
        body = wire.QueryRequest(
            **what,
            k=k,
            exclude_recent_s=exclude_recent_s,
            sequence=sequence,
            stamp_s=stamp_s,
            verify=verify,
        )
        got = wire.QueryResponse.model_validate(self._call("POST", "/v1/query", _json(body)))
        return [_match(m) for m in got.matches]

    # ------------------------------------------------------------------------------- adding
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
        """As `PlaceDatabase.add`; ``robot`` is ignored (the service records the token's)."""
        place = wire.PlaceIn(
            sequence=sequence,
            stamp_s=stamp_s,
            scan=_scan(scan_m),
            pose=_pose(pose),
            sensor=sensor,
            keep_cloud=keep_cloud,
        )
        return self._add([place])[0]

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
        desc = np.asarray(descriptors, np.float32)
        n = len(desc)
        poses = list(poses) if poses is not None else [None] * n
        clouds = list(clouds_m) if clouds_m is not None else [None] * n
        places = [
            wire.PlaceIn(
                sequence=str(seq),
                stamp_s=float(stamp),
                descriptor=wire.Array.of(d),
                cloud=None if cloud is None else wire.Array.of(np.asarray(cloud)[:, :3]),
                pose=_pose(pose),
                sensor=sensor,
            )
            for d, stamp, seq, pose, cloud in zip(
                desc, stamps_s, sequences, poses, clouds, strict=True
            )
        ]
        ids: list[int] = []
        for start in range(0, len(places), wire.MAX_BATCH // 4):  # bodies under the size limit
            ids += self._add(places[start : start + wire.MAX_BATCH // 4])
        return ids

    def merge(self, other: Any, batch: int = 256) -> list[int]:
        """Copy every place of a file database (same method) into the service."""
        from helios_lpr.places import storage

        if other.method.identity != self.method.identity:
            raise ValueError(
                f"cannot merge {other.path} ({other.method.identity}) into {self.url} "
                f"({self.method.identity}): built with other methods or weights"
            )
        ids: list[int] = []
        for _, rows in storage.iter_places(other._conn, batch):
            places = [_row_place(r) for r in rows]
            ids += self._add(places)
        return ids

    def _add(self, places: list[wire.PlaceIn]) -> list[int]:
        body = wire.AddRequest(places=places)
        return wire.AddResponse.model_validate(self._call("POST", "/v1/places", _json(body))).ids


def _scan(scan_m: np.ndarray) -> wire.Array:
    """A scan as sent: its own precision, so the service describes exactly these points."""
    scan = np.asarray(scan_m)
    return wire.Array.of(scan, "<f8" if scan.dtype == np.float64 else "<f4")


def wait_until_serving(url: str, timeout_s: float = 60.0) -> int:
    """Poll ``URL/health`` until it answers 200; returns its place count (OSError on timeout)."""
    import time

    import httpx

    deadline = time.monotonic() + timeout_s
    while True:
        try:
            response = httpx.get(f"{url.rstrip('/')}/health", timeout=2.0)
            if response.status_code == 200:
                return int(response.json()["places"])
        except httpx.HTTPError:
            pass
        if time.monotonic() > deadline:
            raise OSError(f"{url}: no answer from /health within {timeout_s:.0f} s")
        time.sleep(0.1)


def _json(model: Any) -> dict:
    return model.model_dump(mode="json", exclude_none=True)


def _detail(response: Any) -> str:
    try:
        detail = response.json().get("detail", response.text)
    except ValueError:
        detail = response.text
    return detail if isinstance(detail, str) else str(detail)[:500]


def _pose(pose: np.ndarray | None) -> list[float] | None:
    return None if pose is None else np.asarray(pose, np.float64).reshape(16).tolist()


def _row_place(row: tuple) -> wire.PlaceIn:
    """A stored row (sequence, stamp_s, descriptor, pose, cloud, robot, sensor) as a request."""
    from helios_lpr.places import storage

    sequence, stamp_s, blob, pose, cloud, _, sensor = row
    return wire.PlaceIn(
        sequence=sequence,
        stamp_s=stamp_s,
        descriptor=wire.Array.of(np.frombuffer(blob, "<f4")),
        cloud=None if cloud is None else wire.Array.of(storage.decode_cloud(cloud)),
        pose=_pose(storage.decode_pose(pose)),
        sensor=sensor,
    )


def _match(m: wire.MatchOut) -> Match:
    def square(values: list[float] | None) -> np.ndarray | None:
        return None if values is None else np.asarray(values, np.float64).reshape(4, 4)

    return Match(
        m.id,
        m.sequence,
        m.stamp_s,
        m.distance,
        m.score,
        square(m.relative_pose),
        square(m.pose),
        m.robot,
        m.sensor,
    )
