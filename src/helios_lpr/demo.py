"""`helios demo`: the whole pipeline on the embedded simulated default, cached per stage.

1. simulate the preset's dataset (train / val / test splits, four sensors, several sessions);
2. overlap matrices (Eq. 3) of every place and the training tuples;
3. train each learned method for the same small budget (HeLiOS-S and the strongest baselines);
4. describe the test place with every method (learned, untrained reference, handcrafted);
5. evaluate under the HeLiPR protocol (Table I layout) and measure runtime;
6. write the HTML report; check sim-to-real on the real Avia/Aeva sample pairs when present.

Every stage writes its output into the run folder and is skipped when that output exists, so a
second
run reuses the simulated data, overlaps and trained models.
"""

from __future__ import annotations

import functools
import json
import logging
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from helios_lpr.atomic import write_text
from helios_lpr.config import HeliosConfig, apply_overrides, load_config

log = logging.getLogger(__name__)

# The paper's two strongest learned methods; the others (PointNetVLAD alone costs ~4 min of CPU
# here) are one `--methods` away and share the run folder's cached stages.
LEARNED_DEFAULT = ("helios-s", "minkloc3dv2")
HANDCRAFTED_DEFAULT = ("solid", "scancontext")
# `--methods all`: every method of the paper's Table I (HeLiOS as its CPU-sized HeLiOS-S)
ALL_METHODS = ("helios-s", "minkloc3dv2", "pointnetvlad", "logg3d", "casspr", "crossloc3d",
               "solid", "scancontext")
UNTRAINED_REFERENCE = "helios-s (untrained)"
SHIPPED_LABEL = "simhelipr"  # the demo's row for a model's weights shipped in the package

# The loss each method was published with (PROTOCOL.md 5); HeLiOS uses TSAP + guided triplet.
METHOD_LOSS: dict[str, str] = {
    "helios": "helios",
    "helios-s": "helios",
    "minkloc3dv2": "tsap",
    "pointnetvlad": "lazy_quadruplet",
    "logg3d": "lazy_quadruplet",
    "casspr": "batch_hard_triplet",
    "crossloc3d": "batch_hard_triplet",
}


@dataclass(frozen=True)
class DemoPreset:
    """Budget of one demo preset. Every learned method gets the same epochs and minutes."""

    sim_preset: str
    epochs: int
    minutes_per_method: float
    batch_size: int
    chunk_size: int
    milestones: tuple[int, ...]
    runtime_scans: int  # scans timed for the runtime table


DEMO_PRESETS: dict[str, DemoPreset] = {
    "tiny": DemoPreset(
        "tiny",
        epochs=1,
        minutes_per_method=0.5,
        batch_size=16,
        chunk_size=16,
        milestones=(100,),
        runtime_scans=3,
    ),
    "demo": DemoPreset(
        "demo",
        epochs=12,
        minutes_per_method=2.0,
        batch_size=32,  # one chunk: the single-pass step, ~1/3 cheaper than multistage (CPU)
        chunk_size=32,
        milestones=(8,),
        runtime_scans=10,
    ),
}


@dataclass
class DemoResult:
    out_dir: Path
    table_markdown: str
    report_html: Path
    results: dict[str, Any]
    timings_s: dict[str, float] = field(default_factory=dict)
    sim_to_real: dict[str, Any] | None = None


Progress = Callable[[str], None]


def get_preset(name: str) -> DemoPreset:
    try:
        return DEMO_PRESETS[name]
    except KeyError:
        raise ValueError(
            f"unknown demo preset {name!r}; known: {', '.join(DEMO_PRESETS)}"
        ) from None


def training_config(
    preset: DemoPreset, method: str, seed: int = 0, device: str = "cpu"
) -> HeliosConfig:
    """The resolved config that trains ``method`` within the preset's budget on ``device``."""
    if method not in METHOD_LOSS:
        raise ValueError(f"no default loss for method {method!r}; known: {', '.join(METHOD_LOSS)}")
    milestones = "[" + ", ".join(str(m) for m in preset.milestones) + "]"
    return apply_overrides(
        HeliosConfig(),
        [
            f"model.name={method}",
            f"loss.kind={METHOD_LOSS[method]}",
            f"train.epochs={preset.epochs}",
            f"train.max_minutes={preset.minutes_per_method}",
            f"train.batch_size={preset.batch_size}",
            f"train.chunk_size={preset.chunk_size}",
            f"train.milestones={milestones}",
            f"train.seed={seed}",
            f"train.device={device}",
            "train.val_before=true",  # curves start at the untrained network: did training help?
        ],
    )


def read_manifest(path: Path) -> dict:
    """A dataset.json as a dict; ValueError naming the file when it is not a JSON object."""
    try:
        meta = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: not a readable dataset manifest ({exc})") from None
    if not isinstance(meta, dict):
        raise ValueError(
            f"{path}: a dataset manifest is a JSON object, found {type(meta).__name__}; "
            "delete the dataset folder or choose another --out"
        )
    return meta


def ensure_dataset(data_dir: Path, preset: DemoPreset, seed: int, progress: bool) -> Path:
    """Simulate the dataset unless ``data_dir/dataset.json`` holds the same preset+seed."""
    from helios_lpr.simulation import simulate
    from helios_lpr.simulation.dataset import SIMULATOR_VERSION

    manifest = data_dir / "dataset.json"
    if manifest.exists():
        meta = read_manifest(manifest)
        version = meta.get("simulator_version", 1)  # version 1 did not write the key
        if version != SIMULATOR_VERSION:
            raise ValueError(
                f"{data_dir} was simulated by simulator version {version}, this is version "
                f"{SIMULATOR_VERSION} (its scans differ): delete {data_dir} or choose another --out"
            )
        written = meta.get("places_written")  # a `simulate --places` subset lists fewer places
        complete = written is None or len(written) == len(meta.get("spec", {}).get("places", []))
        if meta.get("preset") == preset.sim_preset and meta.get("seed") == seed and complete:
            return data_dir
        raise ValueError(
            f"{data_dir} holds preset {meta.get('preset')!r} seed {meta.get('seed')!r} "
            f"(places {written or 'all'}), not "
            f"{preset.sim_preset!r} seed {seed}: choose another --out or delete it"
        )
    from helios_lpr.simulation.extra import require_sim_extra

    require_sim_extra("helios demo (its simulate stage)")
    return simulate(
        preset.sim_preset,
        data_dir,
        seed=seed,
        progress=progress,
        workers=min(2, os.cpu_count() or 1),
    )


def ensure_overlaps_and_tuples(data_dir: Path, progress: bool) -> None:
    """Overlap matrices of every split's places, tuples of the training split (cached on disk)."""
    from helios_lpr.training.dataset import cache_overlaps, cache_tuples

    config = HeliosConfig()
    for split in ("train", "val", "test"):
        if (data_dir / split).is_dir():
            cache_overlaps(data_dir / split, config, progress)
    cache_tuples(data_dir / "train", config, progress)


def ensure_trained(data_dir: Path, run_dir: Path, config: HeliosConfig, progress: bool) -> Path:
    """Train one method (resuming an interrupted run); returns the checkpoint to evaluate."""
    from helios_lpr.training.loop import train

    done = run_dir / "done.json"
    written = run_dir / "config.yaml"
    if written.exists() and _on_cpu(load_config(written)) != _on_cpu(config):
        raise ValueError(
            f"{run_dir} was trained with another config (budget, loss or seed) than this demo "
            "asks for: choose another --out or delete the folder"
        )
    if not done.exists():
        resume = (run_dir / "last.safetensors").exists()
        rows = train(
            config,
            data_dir,
            run_dir,
            resume=resume,
            progress=progress,
            validate=(data_dir / "val").is_dir(),
        )
        write_text(done, json.dumps({"epochs": len(rows)}, indent=1))
    best = run_dir / "best.safetensors"
    return best if best.exists() else run_dir / "last.safetensors"


def _on_cpu(config: HeliosConfig) -> HeliosConfig:
    """``config`` with train.device=cpu: a run trained on another device is the same run."""
    return apply_overrides(config, ["train.device=cpu"])


@functools.lru_cache(maxsize=4)
def test_location(data_dir: Path, split: str = "test") -> tuple[tuple[Any, Any], ...]:
    """(location, overlap matrix) of every place of a split (default test), read once per folder.

    Every method's evaluation and runtime measurement needs them; caching keeps the overlap files
    from being re-read for each one.
    """
    from helios_lpr.io import list_places, load_location
    from helios_lpr.overlap import load_overlap

    root = data_dir / split
    places = list_places(root)
    if not places:
        raise ValueError(f"{root}: the {split} split has no place")
    out = []
    for place in places:
        location = load_location(root, place)
        out.append((location, load_overlap(root / f"overlap_{place}.npz", location)))
    return tuple(out)


def describe_and_evaluate(
    method: str, describer, retriever, data_dir: Path, cache: Path, progress: bool,
    split: str = "test",
) -> Any:
    """Descriptors of the split's place(s) (cached as .npz in `cache`) and their evaluation."""
    from helios_lpr.evaluation import evaluate
    from helios_lpr.evaluation.protocol import merge_results

    results = []
    for location, overlap in test_location(data_dir, split):
        path = cache / f"descriptors_{location.place}.npz"
        desc = cached_descriptors(path, location, describer, progress)
        results.append(evaluate(desc, overlap, location, HeliosConfig().eval, retriever=retriever))
    result = merge_results(results, method=method) if len(results) > 1 else results[0]
    result.method = method
    return result


def cached_descriptors(path: Path, location: Any, describer, progress: bool) -> dict:
    """The location's descriptors from ``path`` (.npz), described and saved there when absent."""
    from helios_lpr.evaluation.descriptors import (
        describe_location,
        load_descriptors,
        save_descriptors,
    )

    if path.exists():
        return load_descriptors(path)
    desc = describe_location(location, describer, progress=progress)
    save_descriptors(path, desc)
    return desc


def runtime_of(describer, retriever, data_dir: Path, n_scans: int) -> Any:
    """Table V split for one method: inference on raw test scans + retrieval against ~1.6k."""
    from helios_lpr.evaluation.runtime import runtime_report
    from helios_lpr.io import load_scan

    location, _ = test_location(data_dir)[0]
    paths = [p for seq in location.sequences for p in seq.scan_paths]
    step = max(1, len(paths) // max(1, n_scans))
    scans = [load_scan(p, "benchmark") for p in paths[::step][:n_scans]]
    db = describer(scans)
    return runtime_report(
        np.repeat(db, max(1, 1600 // len(db) + 1), axis=0)[:1600],
        db,
        describe=describer,
        scans=scans,
        retriever=retriever,
    )


def real_data_dir() -> Path | None:
    """``HELIOS_REAL_DATA`` or ``../shared/data/real`` next to the working directory, if present."""
    env = os.environ.get("HELIOS_REAL_DATA")
    candidates = [Path(env)] if env else []
    candidates += [
        Path.cwd().parent / "shared" / "data" / "real",
        Path.cwd() / "shared" / "data" / "real",
    ]
    for path in candidates:
        if (path / "helipr_avia").is_dir() and (path / "helipr_aeva").is_dir():
            return path
    return None


def sim_to_real(model, real_dir: Path) -> dict[str, Any]:
    """Is each real Avia scan's nearest Aeva descriptor the one taken at the same moment?"""
    from helios_lpr import describe
    from helios_lpr.io import load_scan

    avia_files = sorted((real_dir / "helipr_avia").glob("*.bin"))
    aeva_files = [real_dir / "helipr_aeva" / f.name for f in avia_files]
    pairs = [(a, b) for a, b in zip(avia_files, aeva_files, strict=True) if b.exists()]
    if len(pairs) < 2:
        raise ValueError(f"{real_dir}: need at least 2 Avia/Aeva pairs with matching names")
    avia = describe(model, [load_scan(a, "helipr-avia") for a, _ in pairs])
    aeva = describe(model, [load_scan(b, "helipr-aeva") for _, b in pairs])
    dist = np.linalg.norm(avia[:, None, :] - aeva[None, :, :], axis=-1)  # (n, n)
    nearest = dist.argmin(axis=1)
    correct = nearest == np.arange(len(pairs))
    return {
        "pairs": [a.name for a, _ in pairs],
        "nearest_aeva": [pairs[j][1].name for j in nearest],
        "correct": int(correct.sum()),
        "n": len(pairs),
        "accuracy": float(correct.mean()),
        "chance": 1.0 / len(pairs),
        "distances": dist.round(4).tolist(),
    }


def run_demo(
    out_dir: str | Path = "runs/demo",
    preset: str = "demo",
    methods: Sequence[str] | None = None,
    seed: int = 0,
    progress: bool = True,
    say: Progress = log.info,
    device: str = "cpu",
) -> DemoResult:
    """Run every stage (skipping those whose outputs exist) and write the report; the networks
    train and describe on ``device`` (cpu, cuda, cuda:N)."""
    from helios_lpr.evaluation import write_report
    from helios_lpr.evaluation.descriptors import (
        handcrafted_describer,
        method_retriever,
        model_describer,
    )
    from helios_lpr.evaluation.report import table_markdown
    from helios_lpr.handcrafted import METHODS
    from helios_lpr.model import list_models
    from helios_lpr.model.registry import build_model
    from helios_lpr.model.weights import shipped_weights_path
    from helios_lpr.training.checkpoint import load_model

    spec = get_preset(preset)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    methods = list(methods) if methods else [*LEARNED_DEFAULT, *HANDCRAFTED_DEFAULT]
    if methods == ["all"]:
        methods = list(ALL_METHODS)
    unknown = [m for m in methods if m not in METHODS and m not in list_models()]
    if unknown:
        raise ValueError(
            f"unknown method(s) {unknown}; models: {list_models()}, handcrafted: {sorted(METHODS)}"
        )
    learned = [m for m in methods if m not in METHODS]
    timings: dict[str, float] = {}

    def stage(name: str, fn: Callable[[], Any]) -> Any:
        say(f"[{len(timings) + 1}] {name} ...")
        start = time.perf_counter()
        value = fn()
        timings[name] = time.perf_counter() - start
        say(f"    {name}: {timings[name]:.1f} s")
        return value

    data_dir = out / "data"
    stage("simulate", lambda: ensure_dataset(data_dir, spec, seed, progress))
    stage("overlap + mining", lambda: ensure_overlaps_and_tuples(data_dir, progress))

    describers: dict[str, tuple[Any, Any]] = {}
    models: dict[str, Any] = {}
    for method in learned:
        run_dir = out / "runs" / method
        config = training_config(spec, method, seed, device)
        ckpt = stage(
            f"train {method}", lambda c=config, r=run_dir: ensure_trained(data_dir, r, c, progress)
        )
        models[method] = load_model(ckpt, device=device)
        describers[method] = (model_describer(models[method]), None)
    if "helios-s" in learned:
        from helios_lpr.training.bn_stats import untrained_reference

        # The seed's initial weights, with BN statistics estimated on training scans (BN's
        # defaults would make the reference another function than the one training starts from).
        untrained = untrained_reference(
            training_config(spec, "helios-s", seed, device), data_dir / "train", seed, device=device
        )
        describers[UNTRAINED_REFERENCE] = (model_describer(untrained), None)
    for method in learned:  # the shipped weights' row beside the short training's
        if shipped_weights_path(method).is_file():
            shipped = build_model(method, weights="simhelipr").to(device).eval()
            describers[f"{method} ({SHIPPED_LABEL})"] = (model_describer(shipped), None)
    for method in methods:
        if method in METHODS:
            describers[method] = (
                handcrafted_describer(METHODS[method]),
                method_retriever(METHODS[method]),
            )

    results: dict[str, Any] = {}
    runtime: dict[str, Any] = {}
    for name, (describer, retriever) in describers.items():
        cache = out / "descriptors" / name.replace(" ", "_").replace("(", "").replace(")", "")
        cache.mkdir(parents=True, exist_ok=True)
        results[name] = stage(
            f"evaluate {name}",
            lambda d=describer, r=retriever, c=cache, n=name: describe_and_evaluate(
                n, d, r, data_dir, c, progress
            ),
        )
        runtime[name] = runtime_of(describer, retriever, data_dir, spec.runtime_scans)

    real = real_data_dir()
    check = None
    if real is not None and "helios-s" in models:
        check = stage("sim-to-real check", lambda: sim_to_real(models["helios-s"], real))
    locations = [loc for loc, _ in test_location(data_dir)]
    extra = {
        "preset": preset,
        "seed": seed,
        "methods": methods,
        "timings_s": timings,
        "budget": {
            "epochs": spec.epochs,
            "minutes_per_method": spec.minutes_per_method,
            "batch_size": spec.batch_size,
        },
    }
    if check is not None:
        extra["sim_to_real"] = {
            k: check[k] for k in ("pairs", "nearest_aeva", "correct", "n", "accuracy", "chance")
        }
        # Not in the console headline: with the two real pairs shared/ holds, any outcome is
        # chance (1/2 right half of the time): it cannot tell a working network from a broken one.
        extra["sim_to_real"]["note"] = (
            f"{check['n']} pairs, chance {check['chance']:.2f}: informational only"
        )
    curves = {f"Training curves: {m}": out / "runs" / m / "curves.png" for m in learned}
    files = write_report(
        results,
        out / "report",
        location=locations,
        extra=extra,
        runtime=runtime,
        title=f"helios demo ({preset})",
        figures={k: v for k, v in curves.items() if v.is_file()},
    )
    return DemoResult(out, table_markdown(results), files["html"], results, timings, check)
