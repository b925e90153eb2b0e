"""`helios evaluate` (the benchmark protocol on one place) and `helios evaluate-cross` (long-term /
unseen-sensor: queries from another dataset root against a HeLiPR-layout database)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import typer

from helios_lpr.cli.app import app, fail
from helios_lpr.cli.options import device_option, device_or_fail


def _parse_groups(items: list[str]) -> dict[str, list[int]] | None:
    """``Bridge01=1,4`` -> {"Bridge01": [1, 4]}."""
    if not items:
        return None
    groups = {}
    for item in items:
        label, sep, sessions = item.partition("=")
        try:
            groups[label.strip()] = [int(s) for s in sessions.split(",") if s.strip()]
        except ValueError:
            groups[label] = []
        if not sep or not label.strip() or not groups[label.strip()]:
            raise ValueError(f"--group {item!r} is not of the form LABEL=1,4")
    return groups


def _parse_pairs(items: list[str]) -> list[tuple[str, str]] | None:
    """``Roundabout01-Aeva:Roundabout03-Aeva`` -> [(database, query)]."""
    if not items:
        return None
    pairs = []
    for item in items:
        db, sep, q = item.partition(":")
        if not sep or not db or not q:
            raise ValueError(f"--pair {item!r} is not of the form DATABASE:QUERY")
        pairs.append((db.strip(), q.strip()))
    return pairs


def _describer(
    method: str | None,
    checkpoint: Path | None,
    batch_size: int,
    device: Any = "cpu",
    conv_backend: str = "torch",
):
    """(describe-batch callable, own retriever or None, label) for --method / --checkpoint; the
    checkpoint's network runs on ``device`` with ``conv_backend`` (model.conv_backend)."""
    from helios_lpr.evaluation.descriptors import (
        handcrafted_describer,
        method_retriever,
        model_describer,
    )

    if method is not None:
        from helios_lpr.handcrafted import METHODS

        if method not in METHODS:
            raise ValueError(f"unknown --method {method!r} (choose from {sorted(METHODS)})")
        m = METHODS[method]
        return handcrafted_describer(m), method_retriever(m), method
    from helios_lpr.devices import apply_conv_backend
    from helios_lpr.model.checkpoint import checkpoint_in, load_model

    file = checkpoint_in(checkpoint)
    # A run folder names the method (runs/demo/runs/helios-s); its files are all called best/last.
    label = Path(checkpoint).name if Path(checkpoint).is_dir() else file.stem
    net = load_model(file, device=device)
    if conv_backend != "torch":  # a loaded model runs the torch backend already
        apply_conv_backend(net, conv_backend, device)
    return model_describer(net, batch_size), None, label


def _weights_describer(
    model_name: str, weights: str, batch_size: int, device: Any = "cpu", conv_backend: str = "torch"
):
    """(describe-batch callable, None, label) for --model NAME --weights simhelipr|FILE."""
    from helios_lpr.devices import apply_conv_backend
    from helios_lpr.evaluation.descriptors import model_describer
    from helios_lpr.model import build_model

    net = build_model(model_name, weights=weights).to(device).eval()
    net = apply_conv_backend(net, conv_backend, device)
    label = f"{model_name}-{weights if weights == 'simhelipr' else Path(weights).stem}"
    return model_describer(net, batch_size), None, label


def _weights_source(model_name: str, weights: str) -> str:
    """What --cache records for --weights: the resolved file's hash."""
    from helios_lpr.evaluation.descriptors import file_sha256
    from helios_lpr.model.weights import resolve_weights

    return f"weights sha256:{file_sha256(resolve_weights(model_name, weights))}"


def _cache_source(method: str | None, checkpoint: Path | None) -> str:
    """What --cache records as the descriptors' maker: the method name or the weights' hash."""
    from helios_lpr.evaluation.descriptors import file_sha256

    if method is not None:
        return f"method {method}"
    from helios_lpr.model.checkpoint import checkpoint_in

    return f"checkpoint sha256:{file_sha256(checkpoint_in(checkpoint))}"


def _sources(
    descriptors: Path | None,
    method: str | None,
    checkpoint: Path | None,
    weights: str | None = None,
) -> None:
    given = [x for x in (descriptors, method, checkpoint, weights) if x is not None]
    if len(given) != 1:
        raise ValueError(
            "give exactly one of --descriptors FILE.npz, --method NAME, --checkpoint RUN, "
            "--weights simhelipr|FILE"
        )


def _runtime(describe, retriever, descriptors: dict, location, k: int, runs: int) -> Any:
    """Table V split on this place: inference on a few raw scans + retrieval vs the largest one."""
    import numpy as np

    from helios_lpr.evaluation.retrieval import FaissRetriever
    from helios_lpr.evaluation.runtime import runtime_report
    from helios_lpr.io import load_scan

    db_name = max(descriptors, key=lambda n: len(descriptors[n]))
    db = np.asarray(descriptors[db_name], np.float32)
    queries = np.concatenate([np.asarray(v, np.float32) for v in descriptors.values()])[:200]
    scans = None
    if describe is not None:
        paths = [p for s in location.sequences for p in s.scan_paths][:runs]
        scans = [load_scan(p, "benchmark") for p in paths]
    return runtime_report(db, queries, k, describe, scans, retriever or FaissRetriever())


def _reranker(location, depth: int) -> Any:
    """--rerank K: GICP verification of each query's top K (None for K = 0)."""
    if depth == 0:
        return None
    from helios_lpr.places.verify import LocationReranker

    return LocationReranker(location, depth)


def _finish(result, json_out: Path | None, report: Path | None, location, runtime, extra) -> None:
    from helios_lpr.evaluation.report import table_markdown, write_report

    if json_out is not None:
        from helios_lpr.atomic import write_text

        write_text(json_out, json.dumps(result.to_json(), indent=1))
        typer.echo(f"wrote {json_out}")
    if report is not None:
        files = write_report(
            result,
            report,
            location=location,
            extra=extra,
            runtime={result.method or "method": runtime} if runtime else None,
        )
        typer.echo(f"wrote {files['html']} (+ metrics.json, table.md, PNGs)")
    typer.echo(table_markdown(result), nl=False)
    if runtime is not None:
        inf = runtime.inference.median_ms if runtime.inference else float("nan")
        typer.echo(
            f"runtime per scan: inference {inf:.1f} ms, retrieval "
            f"{runtime.retrieval_single.median_ms:.2f} ms vs {runtime.database_size} scans"
        )


@app.command("evaluate")
def evaluate_cmd(
    root: Path = typer.Argument(..., help="Folder holding the <Place><NN>-<Sensor>/ folders."),
    place: str | None = typer.Option(None, "--place", help="Place (exact), e.g. Town."),
    overlap: Path | None = typer.Option(
        None,
        "--overlap",
        help="Overlap matrix: our .npz or the benchmark's .txt (default ROOT/overlap_<Place>.npz).",
    ),
    descriptors: Path | None = typer.Option(
        None,
        "--descriptors",
        help=".npz: folder name -> (N, D) in trajectory.csv row order, or `helios describe --out`.",
    ),
    method: str | None = typer.Option(
        None, "--method", help="Handcrafted method: solid, scancontext."
    ),
    checkpoint: Path | None = typer.Option(
        None, "--checkpoint", help="Checkpoint .safetensors or a run folder (best, else last)."
    ),
    json_out: Path | None = typer.Option(None, "--json", help="Write OUT.json (pairs + table)."),
    report: Path | None = typer.Option(None, "--report", help="Write the report folder here."),
    db_pickle: Path | None = typer.Option(
        None, "--db-pickle", help="Benchmark helipr_validation_db.pickle (with --query-pickle)."
    ),
    query_pickle: Path | None = typer.Option(
        None, "--query-pickle", help="Benchmark helipr_validation_query.pickle."
    ),
    group: list[str] = typer.Option(
        [], "--group", help="Table group LABEL=sessions, e.g. Bridge01=1,4."
    ),
    pair: list[str] = typer.Option(
        [], "--pair", help="Only this DATABASE:QUERY pair (repeatable)."
    ),
    save_descriptors: Path | None = typer.Option(
        None, "--save-descriptors", help="Store computed descriptors (.npz) for reuse."
    ),
    cache: Path | None = typer.Option(
        None,
        "--cache",
        help="Keep each folder's descriptors here as it is done; a stopped run resumes from them.",
    ),
    runtime: bool = typer.Option(False, "--runtime", help="Also time inference and retrieval."),
    weights: str | None = typer.Option(
        None,
        "--weights",
        help="Weights for --model: simhelipr (shipped in the package) or a .safetensors file.",
    ),
    model_name: str = typer.Option(
        "helios-s", "--model", help="Network the --weights are for (a build_model name)."
    ),
    rerank: int = typer.Option(
        0, "--rerank", min=0, help="Re-rank each query's top K by GICP fitness (0 = off)."
    ),
    device: str = device_option(),
    config: Path | None = typer.Option(
        None, "--config", help="YAML config (sections `eval`, `model.conv_backend`)."
    ),
    set_: list[str] = typer.Option(
        [], "--set", help="Override, e.g. --set eval.positive_overlap=0.8"
    ),
) -> None:
    """Evaluate descriptors, a handcrafted method or a checkpoint with the HeLiPR protocol.

    True neighbour: overlap > 0.5; Recall@1..30 per (database, query) folder pair; intra pairs
    (same folder) with 90 s warm-up and a database of scans older than t - 30 s; AR@N = unweighted
    mean over pairs; Narrow = Aeva + Avia queries, Wide = Ouster + Velodyne; database = session 01
    of Ouster and of Aeva (Table I). OUT.json = {"pairs": [{"database", "query", "recall": [30] or
    null}], "table": {"Ouster": {"Narrow": [30], "Wide": [30]}, "Aeva": {...}}}.

    Examples:\n
      helios evaluate data/test --place Town --overlap data/test/overlap_Town.npz
      --descriptors town.npz --json town.json --report reports/town\n
      helios evaluate data/test --place Town --method scancontext --json sc.json\n
      helios evaluate data/test --place Town --method solid --rerank 10 --json solid_rr.json\n
      helios evaluate data/test --place Town --checkpoint runs/latest --runtime --report
      reports/helios\n
      helios evaluate data/test --place Town --model helios-s --weights simhelipr --json s.json\n
      helios evaluate data/test --place Town --checkpoint runs/latest --device cuda
      --set model.conv_backend=spconv --json town.json\n
      helios evaluate data/test --place Town --checkpoint runs/logg3d --cache cache/logg3d
      --json logg3d.json   (stopped? the same command resumes from cache/logg3d)\n
      helios evaluate data/test --place Bridge --descriptors bridge.npz --group Bridge01=1,4
      --group Bridge02=2,3 --json bridge.json\n
      helios evaluate data/test --place Roundabout --descriptors r.npz --set
      eval.positive_overlap=0.8
      --pair Roundabout01-Aeva:Roundabout03-Aeva   (homogeneous protocol)\n
      helios evaluate HeLiPR --db-pickle helipr_validation_db.pickle --query-pickle
      helipr_validation_query.pickle --descriptors town.npz --json town.json
    """
    from helios_lpr.config import load_config
    from helios_lpr.evaluation.descriptors import (
        describe_location,
        load_descriptors,
        open_descriptor_cache,
    )
    from helios_lpr.evaluation.descriptors import save_descriptors as save_npz
    from helios_lpr.evaluation.protocol import evaluate, table_pairs

    torch_device = device_or_fail(device)
    try:
        _sources(descriptors, method, checkpoint, weights)
        if cache is not None and descriptors is not None:
            raise ValueError("--cache is for --method/--checkpoint; --descriptors is read as it is")
        full_cfg = load_config(config, set_)
        cfg = full_cfg.eval
        if rerank > cfg.top_k:  # the protocol retrieves top_k candidates: no more to re-rank
            raise ValueError(
                f"--rerank {rerank} exceeds the {cfg.top_k} candidates each query retrieves "
                f"(eval.top_k); use --rerank {cfg.top_k} or raise it with --set eval.top_k={rerank}"
            )
        groups, pairs = _parse_groups(group), _parse_pairs(pair)
        if (db_pickle is None) != (query_pickle is None):
            raise ValueError("--db-pickle and --query-pickle go together")
        if db_pickle is not None:
            from helios_lpr.evaluation.pickles import read_benchmark_pickles

            sets = read_benchmark_pickles(db_pickle, query_pickle, root)
            location, om = sets.location, sets.overlap
            pairs = pairs or sets.pairs
        else:
            from helios_lpr.io import load_location
            from helios_lpr.overlap import load_overlap, require_complete

            if place is None:
                raise ValueError("--place is required (or --db-pickle/--query-pickle)")
            location = load_location(root, place, check_files=descriptors is None)
            overlap = overlap or root / f"overlap_{place}.npz"
            om = require_complete(load_overlap(overlap, location, progress=True), overlap)
        needed = sorted({n for p in (pairs or table_pairs(location, cfg, groups)) for n in p})
        describe, retriever, label = None, None, "descriptors"
        if descriptors is not None:
            desc = load_descriptors(descriptors, location)
            label = descriptors.stem
        else:
            if weights is not None:
                describe, retriever, label = _weights_describer(
                    model_name, weights, cfg.batch_size, torch_device, full_cfg.model.conv_backend
                )
            else:
                describe, retriever, label = _describer(
                    method, checkpoint, cfg.batch_size, torch_device, full_cfg.model.conv_backend
                )
            cache_dir = None
            if cache is not None:
                source = (
                    _weights_source(model_name, weights)
                    if weights is not None
                    else _cache_source(method, checkpoint)
                )
                cache_dir = open_descriptor_cache(cache, source)
            desc = describe_location(
                location, describe, needed, cfg.batch_size, progress=True, cache_dir=cache_dir
            )
            if save_descriptors is not None:
                save_npz(save_descriptors, desc)
                typer.echo(f"wrote {save_descriptors}")
        reranker = _reranker(location, rerank)
        result = evaluate(
            desc,
            om,
            location,
            cfg,
            retriever,
            groups=groups,
            pairs=pairs,
            method=label,
            progress=True,
            reranker=reranker,
        )
        timing = (
            _runtime(describe, retriever, {n: desc[n] for n in needed}, location, cfg.top_k, 20)
            if runtime
            else None
        )
        extra = {
            "root": str(root),
            "place": location.place,
            "config": cfg.model_dump(mode="json"),
            "source": str(descriptors or method or checkpoint or weights),
            "rerank": rerank,
        }
        _finish(result, json_out, report, location, timing, extra)
        if reranker is not None:
            typer.echo(
                f"rerank top {rerank}: {reranker.registrations} registrations, "
                f"{reranker.ms_per_query:.0f} ms per query ({reranker.cpu_ms_per_query:.0f} ms CPU)"
            )
    except (ValueError, OSError) as exc:
        fail(str(exc))


@app.command("evaluate-cross")
def evaluate_cross_cmd(
    db_root: Path = typer.Argument(..., help="HeLiPR-layout root of the database folders."),
    query_root: Path = typer.Argument(..., help="Root of the query folders (another dataset)."),
    db_place: str = typer.Option(..., "--db-place", help="Database place, e.g. KAIST."),
    query_place: str = typer.Option(..., "--query-place", help="Query place in QUERY_ROOT."),
    db_folder: list[str] = typer.Option(
        [], "--db-folder", help="Only these database folders, e.g. KAIST04-Ouster (repeatable)."
    ),
    alignment: Path | None = typer.Option(
        None, "--alignment", help="Text file with the 4x4 query-world -> database-world transform."
    ),
    descriptors: Path | None = typer.Option(
        None, "--descriptors", help=".npz with the folders of both roots."
    ),
    method: str | None = typer.Option(None, "--method", help="Handcrafted method."),
    checkpoint: Path | None = typer.Option(None, "--checkpoint", help="Checkpoint or run folder."),
    voxel_m: float = typer.Option(4.0, "--voxel-m", help="Overlap voxel size (m)."),
    gate_m: float = typer.Option(200.0, "--gate-m", help="Pairs farther apart (2-D, m) are 0."),
    save_overlap: Path | None = typer.Option(
        None, "--save-overlap", help="Store the cross overlap (.npz, combined folders)."
    ),
    json_out: Path | None = typer.Option(None, "--json", help="Write pairs + table JSON."),
    report: Path | None = typer.Option(None, "--report", help="Write the report folder here."),
    config: Path | None = typer.Option(None, "--config", help="YAML config (section `eval`)."),
    set_: list[str] = typer.Option([], "--set", help="Override, e.g. --set eval.top_k=25"),
) -> None:
    """Long-term / unseen-sensor evaluation: queries of another dataset against a HeLiPR database.

    Both roots need poses.csv; the query poses are mapped into the database frame with --alignment
    (the paper aligns MulRan and HeLiPR ground truths with ELite), overlaps (Eq. 3) are computed for
    query/database scans within --gate-m, and every pair is evaluated as an inter pair.

    Examples:\n
      helios evaluate-cross data/helipr data/mulran --db-place KAIST --query-place KAIST
      --db-folder KAIST04-Ouster --alignment kaist01_to_04.txt --checkpoint runs/latest
      --json longterm.json --report reports/longterm\n
      helios evaluate-cross data/test data/unseen --db-place Town --query-place Town
      --descriptors both.npz --json cross.json
    """
    import numpy as np

    from helios_lpr.config import load_config
    from helios_lpr.evaluation.crossdataset import cross_overlap, evaluate_cross_dataset
    from helios_lpr.evaluation.descriptors import describe_location, load_descriptors
    from helios_lpr.io import load_location
    from helios_lpr.types import Location

    try:
        _sources(descriptors, method, checkpoint)
        cfg = load_config(config, set_).eval
        db_loc = load_location(db_root, db_place)
        if db_folder:
            missing = sorted(set(db_folder) - set(db_loc.names))
            if missing:
                raise ValueError(f"--db-folder {missing} not under {db_root} ({db_loc.names})")
            db_loc = Location(db_place, [s for s in db_loc.sequences if s.name in db_folder])
        q_loc = load_location(query_root, query_place)
        transform = np.loadtxt(alignment).reshape(4, 4) if alignment is not None else None
        cross = cross_overlap(
            db_loc, q_loc, transform, voxel_m=voxel_m, gate_m=gate_m, progress=True
        )
        if save_overlap is not None:
            from helios_lpr.overlap import OverlapMatrix
            from helios_lpr.overlap import save_overlap as save_om

            save_om(
                save_overlap,
                OverlapMatrix(
                    cross.matrix,
                    cross.names,
                    cross.counts,
                    cross.location.place,
                    voxel_m,
                    1.5 * voxel_m,
                    gate_m,
                ),
            )
        retriever, label = None, "descriptors"
        if descriptors is not None:
            desc, label = load_descriptors(descriptors, cross.location), descriptors.stem
        else:
            describe, retriever, label = _describer(method, checkpoint, cfg.batch_size)
            desc = describe_location(cross.location, describe, None, cfg.batch_size, progress=True)
        result = evaluate_cross_dataset(desc, cross, cfg, retriever, method=label)
        extra = {
            "db_root": str(db_root),
            "query_root": str(query_root),
            "alignment": None if transform is None else transform.tolist(),
        }
        _finish(result, json_out, report, cross.location, None, extra)
    except (ValueError, OSError) as exc:
        fail(str(exc))
