"""`helios serve`: one place database as an HTTP service for a fleet of robots (FastAPI).

Imported by `helios serve` only (FastAPI is the ``serve`` extra). The service owns the
database (one process, one writer handle; database calls are serialised by a lock, scans are
described and registered outside it). Every route but ``/health`` needs ``Authorization: Bearer
TOKEN`` from the token file: 401 without a known token, 403 for a read token writing. Bodies
above ``max_body_bytes`` are refused with 413 before they are read whole. A place's robot is the
token's robot, never what the request claims. An add answers only after its transaction
committed, so an acknowledged place survives a kill of the service.

    GET  /health                      200 {"status": "ok", "places": N}
    GET  /v1/info          read       method, identity, dim, places, who asks
    GET  /v1/stamps        read       (sequence, stamp_s) of every place
    POST /v1/places        write      AddRequest -> {"ids": [...]}
    POST /v1/query         read       QueryRequest -> {"matches": [...]}
    GET  /v1/map           read       places with a pose, the latest queries made with a pose
    GET  /map                         the map page (HTML; its token goes in #token=...)
"""

from __future__ import annotations

import threading
from collections import deque
from typing import Any

import numpy as np
from fastapi import Depends, FastAPI, HTTPException, Request  # the serve extra
from fastapi.responses import HTMLResponse, JSONResponse

from helios_lpr.places import wire
from helios_lpr.places.database import Match, PlaceDatabase
from helios_lpr.places.tokens import Grant, TokenStore

DEFAULT_MAX_BODY_BYTES = 8 << 20  # a few 8192-point scans
MAP_QUERIES = 200  # latest queries (with a pose) that the map shows


class _TooLarge(Exception):
    pass


class BodyLimit:
    """ASGI middleware: 413 for a body above ``max_bytes`` (declared or streamed)."""

    def __init__(self, app: Any, max_bytes: int) -> None:
        self.app, self.max_bytes = app, max_bytes

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = dict(scope["headers"]).get(b"content-length", b"0")
        if not declared.isdigit() or int(declared) > self.max_bytes:
            await self._refuse(send)
            return
        seen = 0
        started = False

        async def limited_receive() -> dict:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.max_bytes:
                    raise _TooLarge
            return message

        async def tracking_send(message: dict) -> None:
            nonlocal started
            started = started or message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, limited_receive, tracking_send)
        except _TooLarge:
            if not started:
                await self._refuse(send)

    async def _refuse(self, send: Any) -> None:
        import json

        body = json.dumps({"detail": f"request body above {self.max_bytes} bytes"}).encode()
        headers = [(b"content-type", b"application/json"), (b"content-length", b"%d" % len(body))]
        await send({"type": "http.response.start", "status": 413, "headers": headers})
        await send({"type": "http.response.body", "body": body})


def create_app(
    db: PlaceDatabase, tokens: TokenStore, max_body_bytes: int = DEFAULT_MAX_BODY_BYTES
) -> Any:
    """The FastAPI application serving ``db`` (which it does not close)."""
    app = FastAPI(title="helios-lpr places", docs_url=None, redoc_url=None)
    lock = threading.Lock()
    recent: deque[wire.MapQuery] = deque(maxlen=MAP_QUERIES)

    def grant(request: Request) -> Grant:
        header = request.headers.get("authorization", "")
        token = header[7:] if header.lower().startswith("bearer ") else None
        found = tokens.grant(token)
        if found is None:
            raise HTTPException(401, "a valid bearer token is required (helios token add)")
        return found

    def reader(g: Grant = Depends(grant)) -> Grant:
        return g

    def writer(g: Grant = Depends(grant)) -> Grant:
        if not g.allows("write"):
            raise HTTPException(403, f"the token of robot {g.robot!r} may only read")
        return g

    @app.exception_handler(ValueError)
    async def bad_value(_: Request, exc: ValueError) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=422)

    @app.exception_handler(OSError)
    async def storage_error(_: Request, exc: OSError) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=503)

    @app.get("/health")
    def health() -> dict:
        return {"status": "ok", "places": len(db)}

    @app.get("/v1/info")
    def info(g: Grant = Depends(reader)) -> wire.Info:
        with lock:
            return wire.Info(
                method=db.method.name,
                identity=db.method.identity,
                dim=db.dim,
                places=len(db),
                robot=g.robot,
                scope=g.scope,
            )

    @app.get("/v1/stamps")
    def stamps(_: Grant = Depends(reader)) -> wire.Stamps:
        with lock:
            known = sorted(db.known_stamps())
        return wire.Stamps(sequences=[s for s, _ in known], stamps_s=[t for _, t in known])

    @app.post("/v1/places")
    def add(body: wire.AddRequest, g: Grant = Depends(writer)) -> wire.AddResponse:
        return wire.AddResponse(ids=_add(db, lock, body.places, g.robot))

    @app.post("/v1/query")
    def query(body: wire.QueryRequest, g: Grant = Depends(reader)) -> wire.QueryResponse:
        matches = _query(db, lock, body)
        if body.pose is not None:
            recent.append(_map_query(g.robot, body, matches))
        return wire.QueryResponse(matches=[_match_out(m) for m in matches])

    @app.get("/v1/map")
    def map_data(_: Grant = Depends(reader)) -> wire.MapData:
        with lock:
            rows = db.positions()
            queries = list(recent)
        keys = ("id", "sequence", "stamp_s", "robot", "sensor", "x", "y")
        places = [wire.MapPlace(**dict(zip(keys, r, strict=True))) for r in rows]
        return wire.MapData(places=places, queries=queries)

    @app.get("/map", response_class=HTMLResponse)
    def map_page() -> str:
        from helios_lpr.places.map_page import MAP_HTML

        return MAP_HTML

    return BodyLimit(app, max_body_bytes)


def _one_of(scan: wire.Array | None, descriptor: wire.Array | None) -> None:
    if (scan is None) == (descriptor is None):
        raise ValueError("give exactly one of scan and descriptor")


def _add(db: PlaceDatabase, lock: threading.Lock, places: list[wire.PlaceIn], robot: str):
    """Describe outside the lock, then store the batch in one transaction per sensor."""
    from helios_lpr.places.verify import prepare_cloud

    desc, clouds = [], []
    for p in places:
        _one_of(p.scan, p.descriptor)
        if p.scan is not None:
            scan = p.scan.numpy()
            desc.append(db.method.describe([scan])[0])
            clouds.append(prepare_cloud(scan, db.verify_config) if p.keep_cloud else None)
        else:
            desc.append(p.descriptor.numpy().reshape(-1))
            clouds.append(None if p.cloud is None else p.cloud.numpy())
    poses = [None if p.pose is None else np.reshape(p.pose, (4, 4)) for p in places]
    ids: list[int] = [0] * len(places)
    with lock:
        for sensor in dict.fromkeys(p.sensor for p in places):
            rows = [i for i, p in enumerate(places) if p.sensor == sensor]
            got = db.add_descriptors(
                np.stack([desc[i] for i in rows]),
                [places[i].stamp_s for i in rows],
                [places[i].sequence for i in rows],
                [poses[i] for i in rows],
                [clouds[i] for i in rows],
                robot=robot,
                sensor=sensor,
            )
            for i, place_id in zip(rows, got, strict=True):
                ids[i] = place_id
    return ids


def _query(db: PlaceDatabase, lock: threading.Lock, body: wire.QueryRequest) -> list[Match]:
    from helios_lpr.places.verify import prepare_cloud

    _one_of(body.scan, body.descriptor)
    if body.verify and body.scan is None:
        raise ValueError("verify needs the scan, not a descriptor")
    scan = body.scan.numpy() if body.scan is not None else None
    descriptor = db.method.describe([scan])[0] if scan is not None else body.descriptor.numpy()
    with lock:
        matches = db.query_descriptor(
            descriptor.reshape(-1), body.k, body.exclude_recent_s, body.sequence, body.stamp_s
        )
        clouds = [db.cloud(m.id) for m in matches] if body.verify else []
    if body.verify and matches:  # registrations (100s of ms) outside the lock: adds go on
        matches = db.verified(prepare_cloud(scan, db.verify_config), matches, clouds)
    return matches


def _map_query(robot: str, body: wire.QueryRequest, matches: list[Match]) -> wire.MapQuery:
    candidates = [wire.MapCandidate(id=m.id, distance=m.distance, score=m.score) for m in matches]
    x, y = body.pose[3], body.pose[7]  # row-major 4x4: the translation's x and y
    return wire.MapQuery(robot=robot, sequence=body.sequence, x=x, y=y, candidates=candidates)


def _match_out(m: Match) -> wire.MatchOut:
    def flat(a: np.ndarray | None) -> list[float] | None:
        return None if a is None else np.asarray(a, np.float64).ravel().tolist()

    return wire.MatchOut(
        id=m.id,
        sequence=m.sequence,
        stamp_s=m.stamp_s,
        distance=m.distance,
        score=m.score,
        relative_pose=flat(m.relative_pose),
        pose=flat(m.pose),
        robot=m.robot,
        sensor=m.sensor,
    )
