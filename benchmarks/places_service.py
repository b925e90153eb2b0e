"""A bounded load test of `helios serve` on loopback, against the file API in the same run.

8 simulated robots (two per HeLiPR sensor: Ouster, Velodyne, Avia, Aeva), each a process with
its own token, add and query synthetic 256-d descriptors (HeLiOS-S's size) at once, a fixed number
of requests each, against a service whose database already holds N places. Reference: the same
requests, one after another, through the file API in one process (`PlaceDatabase` on a copy of
the same database); and one client alone, one request after another, before the robots start.
Then a crash check: robots add until the service is killed with SIGKILL; the
service is restarted, and every add it had acknowledged must be stored once, under its id.

    python benchmarks/places_service.py --sizes 10000,100000 --requests 100

Prints one JSON line per size and per crash check; only 127.0.0.1 is used.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

DIM = 256
SENSORS = ("Ouster", "Velodyne", "Avia", "Aeva")
ROBOTS = [(f"Robot{i + 1:02d}", SENSORS[i // 2]) for i in range(8)]  # two of each sensor


def _prefill(path: Path, size: int, seed: int) -> None:
    """A database of ``size`` places (one transaction) with its index file written."""
    from helios_lpr.places import PlaceDatabase

    rng = np.random.default_rng(seed)
    with PlaceDatabase.open(path, method="solid") as db:
        for start in range(0, size, 20000):
            n = min(20000, size - start)
            desc = rng.standard_normal((n, DIM)).astype(np.float32)
            db.add_descriptors(
                desc, np.arange(start, start + n, dtype=np.float64), ["Map-Ouster"] * n
            )


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _serve(db: Path, tokens: Path, port: int) -> subprocess.Popen:
    from helios_lpr.places.client import wait_until_serving

    code = "import sys; from helios_lpr.cli import main; sys.argv[0] = 'helios'; main()"
    args = ["serve", str(db), "--tokens", str(tokens), "--host", "127.0.0.1", "--port", str(port)]
    proc = subprocess.Popen([sys.executable, "-c", code, *args], env={**os.environ})
    try:
        wait_until_serving(f"http://127.0.0.1:{port}", timeout_s=300)
    except OSError:
        proc.kill()
        raise
    return proc


def _robot(
    url: str, token: str, robot: int, requests: int, seed: int, ready, start, results
) -> None:
    """Alternate add and query; report (kind, seconds) per request."""
    from helios_lpr.places import PlaceDatabase

    name, sensor = ROBOTS[robot]
    rng = np.random.default_rng(seed + robot)
    timings: list[tuple[str, float]] = []
    with PlaceDatabase.open(url, token=token) as client:
        ready.put(robot)
        start.wait()
        for i in range(requests):
            desc = rng.standard_normal(DIM).astype(np.float32)
            t0 = time.perf_counter()
            if i % 2 == 0:
                client.add_descriptors(desc[None], [float(i)], [f"{name}-{sensor}"], sensor=sensor)
                timings.append(("add", time.perf_counter() - t0))
            else:
                client.query_descriptor(desc, k=5, sequence=f"{name}-{sensor}")
                timings.append(("query", time.perf_counter() - t0))
    results.put(timings)


def _single_client(url: str, token: str, requests: int, seed: int) -> dict[str, float]:
    """Median ms per request of one client alone, one request after another, per kind."""
    import httpx

    from helios_lpr.places import PlaceDatabase

    rng = np.random.default_rng(seed + 100)
    times: dict[str, list[float]] = {"health": [], "add": [], "query": []}
    with PlaceDatabase.open(url, token=token) as client, httpx.Client() as plain:
        for i in range(requests):
            desc = rng.standard_normal(DIM).astype(np.float32)
            for kind in times:
                t0 = time.perf_counter()
                if kind == "health":
                    plain.get(f"{url}/health")
                elif kind == "add":
                    client.add_descriptors(desc[None], [float(i)], ["Solo-Ouster"])
                else:
                    client.query_descriptor(desc, k=5, sequence="Solo-Ouster")
                times[kind].append(1e3 * (time.perf_counter() - t0))
    return {f"single_client_{k}_ms": statistics.median(v) for k, v in times.items()}


def _direct(path: Path, requests: int, seed: int) -> float:
    """Requests per second of the same mix through the file API, one process."""
    from helios_lpr.places import PlaceDatabase

    with PlaceDatabase.open(path, method=None) as db:
        t0 = time.perf_counter()
        for robot, (name, sensor) in enumerate(ROBOTS):
            rng = np.random.default_rng(seed + robot)
            for i in range(requests):
                desc = rng.standard_normal(DIM).astype(np.float32)
                if i % 2 == 0:
                    db.add_descriptors(desc[None], [float(i)], [f"{name}-{sensor}"], sensor=sensor)
                else:
                    db.query_descriptor(desc, k=5, sequence=f"{name}-{sensor}")
        return len(ROBOTS) * requests / (time.perf_counter() - t0)


def _tokens(folder: Path) -> tuple[Path, list[str]]:
    from helios_lpr.places.tokens import add_token

    path = folder / "tokens.json"
    return path, [add_token(path, name, "write") for name, _ in ROBOTS]


def _percentile_ms(values: list[float], q: float) -> float:
    return 1e3 * float(np.percentile(values, q)) if values else float("nan")


def load(size: int, requests: int, seed: int) -> dict:
    """Service throughput and latency at ``size`` places, and the file API's in the same run."""
    ctx = mp.get_context("spawn")
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        db = folder / "served.sqlite"
        _prefill(db, size, seed)
        for suffix in ("", ".faiss"):
            shutil.copy(f"{db}{suffix}", folder / f"direct.sqlite{suffix}")
        tokens, secrets = _tokens(folder)
        port = _free_port()
        server = _serve(db, tokens, port)
        try:
            single = _single_client(f"http://127.0.0.1:{port}", secrets[0], 50, seed)
            ready, start, results = ctx.Queue(), ctx.Event(), ctx.Queue()
            url = f"http://127.0.0.1:{port}"
            procs = [
                ctx.Process(
                    target=_robot,
                    args=(url, secrets[r], r, requests, seed, ready, start, results),
                )
                for r in range(len(ROBOTS))
            ]
            for p in procs:
                p.start()
            for _ in procs:  # every robot started and connected (its token checked) first
                ready.get(timeout=600)
            t0 = time.perf_counter()
            start.set()
            timings = [t for _ in procs for t in results.get(timeout=600)]
            wall = time.perf_counter() - t0
            for p in procs:
                p.join()
        finally:
            server.send_signal(signal.SIGTERM)
            server.wait(timeout=120)
        direct = _direct(folder / "direct.sqlite", requests, seed)
    adds = [s for kind, s in timings if kind == "add"]
    queries = [s for kind, s in timings if kind == "query"]
    service_rate = len(timings) / wall
    return {
        "places": size,
        "robots": len(ROBOTS),
        "requests": len(timings),
        "adds_per_s": len(adds) / wall,
        "queries_per_s": len(queries) / wall,
        "add_p50_ms": _percentile_ms(adds, 50),
        "add_p99_ms": _percentile_ms(adds, 99),
        "query_p50_ms": _percentile_ms(queries, 50),
        "query_p99_ms": _percentile_ms(queries, 99),
        "service_requests_per_s": service_rate,
        "direct_requests_per_s": direct,
        "ratio_service_over_direct": service_rate / direct,
        **single,
    }


def _adder(url: str, token: str, robot: int, results) -> None:
    """Add until the service goes away; report every acknowledged (sequence, stamp, id)."""
    from helios_lpr.places import PlaceDatabase

    name, sensor = ROBOTS[robot]
    rng = np.random.default_rng(robot)
    acknowledged = []
    try:
        with PlaceDatabase.open(url, token=token) as client:
            for i in range(100000):
                desc = rng.standard_normal((1, DIM)).astype(np.float32)
                sequence = f"{name}-{sensor}"
                place_id = client.add_descriptors(desc, [float(i)], [sequence], sensor=sensor)[0]
                acknowledged.append((sequence, float(i), place_id))
    except OSError:
        pass  # the service was killed
    results.put(acknowledged)


def _wait_for_places(url: str, count: int) -> None:
    import httpx

    deadline = time.monotonic() + 600
    while httpx.get(f"{url}/health", timeout=10).json()["places"] < count:
        if time.monotonic() > deadline:
            raise RuntimeError(f"{url} did not reach {count} places")
        time.sleep(0.05)


def crash(size: int, min_added: int, seed: int) -> dict:
    """SIGKILL the service under 8 adding robots after ``min_added`` adds, restart it: every
    acknowledged add must be stored once, under its id."""
    from helios_lpr.places import PlaceDatabase

    ctx = mp.get_context("spawn")
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        db = folder / "served.sqlite"
        _prefill(db, size, seed)
        tokens, secrets = _tokens(folder)
        port = _free_port()
        server = _serve(db, tokens, port)
        url = f"http://127.0.0.1:{port}"
        results = ctx.Queue()
        procs = [
            ctx.Process(target=_adder, args=(url, secrets[r], r, results))
            for r in range(len(ROBOTS))
        ]
        for p in procs:
            p.start()
        _wait_for_places(url, size + min_added)
        server.send_signal(signal.SIGKILL)  # mid-load: robots are adding
        server.wait()
        acknowledged = [a for _ in procs for a in results.get(timeout=600)]
        for p in procs:
            p.join()
        server = _serve(db, tokens, port)  # restart: the service reopens the file
        try:
            with PlaceDatabase.open(url, token=secrets[0]) as client:
                stored = len(client)
        finally:
            server.send_signal(signal.SIGTERM)
            server.wait(timeout=120)
        with PlaceDatabase.open(db, method=None, readonly=True) as check:
            conn = check._conn
            found = {
                (s, t): (i, n)
                for s, t, i, n in conn.execute(
                    "SELECT sequence, stamp_s, min(id), count(*) FROM places "
                    "GROUP BY sequence, stamp_s"
                )
            }
    missing = [a for a in acknowledged if (a[0], a[1]) not in found]
    wrong = [a for a in acknowledged if found.get((a[0], a[1]), (a[2], 1)) != (a[2], 1)]
    return {
        "crash_check_places_before": size,
        "acknowledged_adds": len(acknowledged),
        "stored_after_restart": stored,
        "missing": len(missing),
        "duplicated_or_other_id": len(wrong),
        "ok": not missing and not wrong and stored >= size + len(acknowledged),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", default="10000", help="places already stored, comma-separated")
    parser.add_argument("--requests", type=int, default=100, help="requests per robot")
    parser.add_argument(
        "--kill-after-adds", type=int, default=500, help="crash check: kill the service after"
    )
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    cpu = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
    model = next(
        (line.split(":", 1)[1].strip() for line in cpu.splitlines() if "Model name" in line), "?"
    )
    print(
        json.dumps({"cpu": model, "cores": os.cpu_count(), "load_avg": os.getloadavg()}), flush=True
    )
    for size in map(int, args.sizes.split(",")):
        print(json.dumps(load(size, args.requests, args.seed)), flush=True)
    print(
        json.dumps(crash(int(args.sizes.split(",")[0]), args.kill_after_adds, args.seed)),
        flush=True,
    )


if __name__ == "__main__":
    main()
