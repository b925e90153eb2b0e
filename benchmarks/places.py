"""Place database costs, each against a reference measured in the same run.

latency: add and query of `PlaceDatabase` at N places (synthetic 256-d descriptors, the size of
  HeLiOS-S's), against the stateless retrieval that `helios evaluate` runs (FaissRetriever.search
  over the same array, index built per call) and against the raw faiss search of the same index.
rerank: AR@1 of the benchmark protocol on one place without and with GICP re-ranking of the top K
  (`helios evaluate --rerank K`), per method, with ms per query of the verification against the
  descriptor retrieval's.

    python benchmarks/places.py latency --sizes 10000,100000
    python benchmarks/places.py rerank /tmp/d/demo/test --place Town --depth 10 \\
        --methods solid,scancontext,helios-s@simhelipr --out rerank.json
    python benchmarks/places.py rerank data/Town/test --place Town --query-every 20 \\
        --methods solid --descriptors solid=runs/town_solid.npz      # full scale, verify 1/20
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

DIM = 256  # HeLiOS-S descriptor size


def latency(size: int, queries: int, seed: int) -> dict[str, float]:
    """CPU ms per add (one place, one transaction), per bulk add, per query; references alike."""
    from helios_lpr.evaluation.retrieval import FaissRetriever
    from helios_lpr.places import PlaceDatabase

    rng = np.random.default_rng(seed)
    desc = rng.standard_normal((size, DIM)).astype(np.float32)
    stamps = np.arange(size, dtype=np.float64) * 0.1
    names = [f"Robot{1 + i % 2:02d}-Ouster" for i in range(size)]
    probe = rng.standard_normal((queries, DIM)).astype(np.float32)
    out: dict[str, float] = {"places": size}
    with tempfile.TemporaryDirectory() as tmp:
        db = PlaceDatabase.open(Path(tmp) / "db.sqlite", method="solid")  # no network needed
        db.add_descriptors(desc[:100], stamps[:100], names[:100])  # warm-up: imports, faiss index
        start, start_cpu = time.perf_counter(), time.process_time()
        db.add_descriptors(desc[100:-100], stamps[100:-100], names[100:-100])  # one transaction
        out["bulk_add_us_per_place"] = 1e6 * (time.process_time() - start_cpu) / (size - 200)
        out["wall_bulk_add_us_per_place"] = 1e6 * (time.perf_counter() - start) / (size - 200)
        start, start_cpu = time.perf_counter(), time.process_time()
        for i in range(size - 100, size):  # one transaction each, as `add` in a SLAM loop
            db.add_descriptors(desc[i : i + 1], stamps[i : i + 1], names[i : i + 1])
        out["add_ms"] = 1e3 * (time.process_time() - start_cpu) / 100
        out["wall_add_ms"] = 1e3 * (time.perf_counter() - start) / 100
        index, retriever = db._index._vectors, FaissRetriever()  # the bare faiss index
        calls = {  # interleaved per probe, so that load bursts on a shared machine hit all alike
            "query_ms": lambda q: db.query_descriptor(q),
            "query_own_sequence_ms": lambda q: db.query_descriptor(q, sequence="Robot01-Ouster"),
            "faiss_only_ms": lambda q: index.search(q[None], 5),
            "evaluate_retrieval_ms": lambda q: retriever.search(desc, q[None], 5),
        }
        times: dict[str, list[float]] = {name: [] for name in calls}
        walls: dict[str, list[float]] = {name: [] for name in calls}
        for i, q in enumerate(probe):
            for name, call in calls.items():
                if name == "evaluate_retrieval_ms" and i % 10:
                    continue  # it rebuilds the index per call: every 10th probe is enough
                start, start_cpu = time.perf_counter(), time.process_time()
                call(q)
                times[name].append(1e3 * (time.process_time() - start_cpu))
                walls[name].append(1e3 * (time.perf_counter() - start))
        # CPU time: on a machine shared with other work, wall times of a few ms mostly measure
        # the scheduler; the wall medians are kept beside them
        out.update({name: statistics.median(t) for name, t in times.items()})
        out.update({f"wall_{name}": statistics.median(t) for name, t in walls.items()})
        start = time.perf_counter()
        db.close()
        out["close_s"] = time.perf_counter() - start
        start = time.perf_counter()
        PlaceDatabase.open(Path(tmp) / "db.sqlite", method="solid").close()
        out["reopen_s"] = time.perf_counter() - start
    return out


def _ar1(result) -> dict[str, float]:
    cells = {
        f"{db} {width}": values[0]
        for table in result.tables.values()
        for db, row in table.items()
        for width, values in row.items()
        if values is not None
    }
    cells["mean"] = float(np.mean(list(cells.values())))
    return cells


def _describer(method: str):
    """``name`` or ``name@weights`` (models: ``helios-s@simhelipr`` or a weights / run path;
    without weights, the untrained network of torch seed 0)."""
    from helios_lpr.places.methods import load_method

    name, _, weights = method.partition("@")
    loaded = load_method(name, weights or None)
    return loaded.describe, loaded.search


class EveryNthQuery:
    """Verifies the queries whose folder row is a multiple of ``every`` and leaves the others in
    descriptor order: a full-scale place (thousands of queries at ~0.3 s each) then costs 1/every,
    and `subset_ar1` scores both orders on the same verified queries."""

    def __init__(self, reranker, every: int) -> None:
        self.reranker, self.every, self.depth = reranker, every, reranker.depth

    def __call__(self, database: str, query: str, query_rows, candidates):
        orders = np.tile(np.arange(candidates.shape[1], dtype=np.int64), (len(query_rows), 1))
        chosen = np.flatnonzero(np.asarray(query_rows) % self.every == 0)
        if len(chosen):
            orders[chosen] = self.reranker(database, query, query_rows[chosen], candidates[chosen])
        return orders


def subset_ar1(result, every: int) -> dict[str, float]:
    """`_ar1` over the queries whose row is a multiple of ``every`` (per pair, then the mean of a
    cell's pairs, as the protocol averages)."""
    cells: dict[str, float] = {}
    for group in result.tables:
        for db, row in result.cells[group].items():
            for width, keys in row.items():
                recalls = []
                for d, q in keys:
                    o = result.pair(d, q).outcomes
                    keep = o.has_true & (o.query_index % every == 0)
                    if keep.any():
                        recalls.append(float(o.top1_correct[keep].mean()))
                if recalls:
                    cells[f"{db} {width}"] = float(np.mean(recalls))
    cells["mean"] = float(np.mean(list(cells.values())))
    return cells


def rerank(
    root: Path,
    place: str,
    depth: int,
    methods: list[str],
    db_sensors: list[str] | None = None,
    every: int = 1,
    descriptors: dict[str, Path] | None = None,
    groups: dict[str, list[int]] | None = None,
) -> dict[str, dict]:
    """AR@1 without / with re-ranking per method, verification and retrieval ms per query.

    ``every`` > 1 verifies every n-th query row only (``EveryNthQuery``); ``ar1`` is then the whole
    place's and ``ar1_subset`` / ``ar1_rerank`` both score the verified queries alone.
    ``descriptors``: method -> a descriptor .npz of this place to use instead of describing.
    ``db_sensors`` keeps the Table I pairs of these database sensors only (default: all).
    ``groups``: Table I groups, label -> sessions (e.g. {"Bridge01": [1, 4]}), as `evaluate`'s.
    Clouds and registration scores are shared by the methods: a (query, candidate) pair that an
    earlier method verified costs nothing later, so ``rerank_ms_per_query`` is measured on the
    first method alone and the later ones show what their new pairs cost.
    """
    from helios_lpr.evaluation.descriptors import describe_location, load_descriptors
    from helios_lpr.evaluation.protocol import evaluate, table_pairs
    from helios_lpr.io import load_location
    from helios_lpr.overlap import load_overlap
    from helios_lpr.places.verify import LocationReranker
    from helios_lpr.types import FolderName

    location = load_location(root, place)
    om = load_overlap(root / f"overlap_{place}.npz", location)
    pairs = [
        (d, q)
        for d, q in table_pairs(location, groups=groups)
        if db_sensors is None or FolderName.parse(d).sensor in db_sensors
    ]
    clouds: dict = {}  # prepared once, shared by the methods' rerankers
    scores: dict = {}
    out: dict[str, dict] = {}
    for method in methods:
        describe, search = _describer(method)
        retriever = None
        if search is not None:
            retriever = type("Own", (), {"search": staticmethod(search)})()
        if method in (descriptors or {}):  # computed before, e.g. by `helios evaluate`
            desc = load_descriptors(descriptors[method], location)
        else:
            desc = describe_location(location, describe, progress=False)
        start = time.perf_counter()
        plain = evaluate(desc, om, location, retriever=retriever, pairs=pairs, groups=groups)
        plain_s = time.perf_counter() - start
        reranker = LocationReranker(location, depth, clouds=clouds, scores=scores)
        chosen = reranker if every == 1 else EveryNthQuery(reranker, every)
        verified = evaluate(
            desc, om, location, retriever=retriever, pairs=pairs, groups=groups, reranker=chosen
        )
        all_queries = max(1, sum(p.num_queries for p in plain.pairs))  # verified or not
        out[method] = {
            "ar1": _ar1(plain),
            "ar1_subset": subset_ar1(plain, every),
            "ar1_rerank": subset_ar1(verified, every),
            "query_every": every,
            "queries": reranker.queries,
            "registrations": reranker.registrations,
            "rerank_ms_per_query": reranker.ms_per_query,
            "rerank_cpu_ms_per_query": reranker.cpu_ms_per_query,
            "evaluate_ms_per_query": 1e3 * plain_s / all_queries,
            # the verified queries' cost: verification plus the whole evaluation's share
            "evaluate_rerank_ms_per_query": reranker.ms_per_query + 1e3 * plain_s / all_queries,
        }
        print(json.dumps({method: out[method]}), flush=True)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="what", required=True)
    lat = sub.add_parser("latency")
    lat.add_argument("--sizes", default="10000,100000")
    lat.add_argument("--queries", type=int, default=200)
    lat.add_argument("--seed", type=int, default=0)
    rr = sub.add_parser("rerank")
    rr.add_argument("root", type=Path)
    rr.add_argument("--place", default="Town")
    rr.add_argument("--depth", type=int, default=10)
    rr.add_argument("--methods", default="solid,scancontext,helios-s")
    rr.add_argument("--db-sensors", default=None, help="e.g. Ouster (default: Ouster,Aeva)")
    rr.add_argument("--query-every", type=int, default=1,
                    help="verify every n-th query row only (full-scale places)")
    rr.add_argument("--descriptors", action="append", default=[], metavar="METHOD=NPZ",
                    help="reuse a method's descriptors (.npz of `helios evaluate "
                    "--save-descriptors`); repeatable")
    rr.add_argument("--group", action="append", default=[], metavar="LABEL=SESSIONS",
                    help="Table I group as in `helios evaluate`, e.g. Bridge01=1,4; repeatable")
    rr.add_argument("--out", type=Path)
    args = parser.parse_args()
    if args.what == "latency":
        for size in map(int, args.sizes.split(",")):
            r = latency(size, args.queries, args.seed)
            over_faiss = r["query_ms"] / r["faiss_only_ms"]
            over_evaluate = r["evaluate_retrieval_ms"] / r["query_ms"]
            print(
                f"{size:>7d} places (CPU time): add {r['add_ms']:.2f} ms (bulk "
                f"{r['bulk_add_us_per_place']:.0f} us/place), query {r['query_ms']:.2f} ms (own "
                f"sequence excluded {r['query_own_sequence_ms']:.2f} ms); faiss alone "
                f"{r['faiss_only_ms']:.2f} ms -> x{over_faiss:.2f}; evaluate's per-call retrieval "
                f"{r['evaluate_retrieval_ms']:.2f} ms -> x{over_evaluate:.1f} faster; close "
                f"{r['close_s']:.2f} s, reopen {r['reopen_s']:.2f} s"
            )
            print(json.dumps(r))
        return
    sensors = args.db_sensors.split(",") if args.db_sensors else None
    groups = {}
    for item in args.group:
        label, _, sessions = item.partition("=")
        if not label or not sessions:
            parser.error(f"--group {item!r} is not of the form LABEL=1,4")
        groups[label] = [int(s) for s in sessions.split(",")]
    result = rerank(
        args.root, args.place, args.depth, args.methods.split(","), sensors, args.query_every,
        {m: Path(f) for m, _, f in (d.partition("=") for d in args.descriptors)},
        groups or None,
    )
    for method, r in result.items():
        print(
            f"{method:12s} AR@1 mean {r['ar1_subset']['mean']:.3f} -> "
            f"{r['ar1_rerank']['mean']:.3f} "
            f"on {r['queries']} verified queries (all queries: {r['ar1']['mean']:.3f}) "
            f"with top-{args.depth} re-ranking; {r['rerank_ms_per_query']:.0f} ms per query "
            f"(x{r['evaluate_rerank_ms_per_query'] / r['evaluate_ms_per_query']:.0f} the "
            f"descriptor evaluation's {r['evaluate_ms_per_query']:.2f} ms)"
        )
    if args.out is not None:
        args.out.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
