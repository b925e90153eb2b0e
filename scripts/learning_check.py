"""Does a short CPU training run beat the untrained network and SOLID? (issue 6's acceptance check)

Trains one model on DATA/train with per-epoch validation on DATA/val (starting from the untrained
network), then evaluates the best checkpoint, the same network untrained, SOLID and Scan Context on
DATA/test under the benchmark protocol. Writes OUT/curves.png (loss per step, validation AR@1 per
epoch with SOLID's and the untrained network's validation AR@1 as reference lines), OUT/table.md
and OUT/summary.json.

Example (the demo preset's data, as written by `helios demo`):

    python scripts/learning_check.py --data runs/demo/data --out runs/learning_check --epochs 3

One test place is small (the demo's Town: 552 scans, 4 cells), so `--extra-test DIR` (repeatable)
also evaluates every method on DIR/test, e.g. the demo's Town in worlds of held-out seeds:

    helios simulate --preset demo --seed 1 --places Town --out runs/demo_seed1
    helios overlap runs/demo_seed1/test Town
    python scripts/learning_check.py ... --extra-test runs/demo_seed1
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", type=Path, required=True, help="dataset with train/ val/ test/")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--model", default="helios-s")
    parser.add_argument("--epochs", type=int, default=3)
    parser.add_argument(
        "--constant-lr",
        action="store_true",
        help="keep Adam at 1e-3 (default: the paper's 80-epoch LR steps scaled to --epochs)",
    )
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="config override after the check's own, e.g. "
                        "'model.overrides={\"attention\": \"none\"}' (repeatable)")
    parser.add_argument("--extra-test", type=Path, action="append", default=[],
                        help="another dataset whose test split is also evaluated (repeatable)")
    parser.add_argument("--train-place", default="auto",
                        help="a training place evaluated at every validation (train_ar1) and at "
                        "the end beside the test places; auto = the first; none = off")
    parser.add_argument("--train-place-stride", type=int, default=1,
                        help="evaluate every n-th scan of each of its folders (a fixed subsample)")
    args = parser.parse_args()
    from helios_lpr.allocator import keep_freed_memory

    keep_freed_memory()  # as the helios command does
    names = [d.name for d in args.extra_test]
    if len(set(names)) < len(names):  # the descriptor caches are keyed by the folder name
        parser.error(f"--extra-test folders need distinct names, got {names}")

    from helios_lpr.config import apply_overrides
    from helios_lpr.demo import describe_and_evaluate, get_preset, training_config
    from helios_lpr.evaluation.descriptors import (
        handcrafted_describer,
        method_retriever,
        model_describer,
    )
    from helios_lpr.evaluation.report import table_markdown
    from helios_lpr.handcrafted import METHODS
    from helios_lpr.training.bn_stats import untrained_reference
    from helios_lpr.training.checkpoint import load_model
    from helios_lpr.training.loop import train
    from helios_lpr.training.plot import plot_training_curves
    from helios_lpr.training.validation import mean_ar1, training_place

    args.out.mkdir(parents=True, exist_ok=True)
    milestones = [1000] if args.constant_lr else scaled_milestones(args.epochs)
    config = apply_overrides(
        training_config(get_preset("demo"), args.model, args.seed),
        [f"train.epochs={args.epochs}", "train.max_minutes=null",
         f"train.milestones={milestones}",
         f"train.batch_size={args.batch}", f"train.chunk_size={args.batch}",
         f"train.train_place={'null' if args.train_place == 'none' else args.train_place}",
         f"train.train_place_stride={args.train_place_stride}", *args.set],
    )
    run = args.out / "run"
    done = run / "done.json"  # holds the training times, so a rerun reports the run's own
    if not done.exists():
        start, cpu = time.perf_counter(), time.process_time()
        train(config, args.data, run, resume=(run / "last.safetensors").exists(), progress=True)
        done.write_text(json.dumps({"train_wall_s": time.perf_counter() - start,
                                    "train_cpu_s": time.process_time() - cpu}))
    times = json.loads(done.read_text())
    train_s = times.get("train_wall_s", float("nan"))  # nan: a run finished by an older script
    train_cpu_s = times.get("train_cpu_s", float("nan"))

    trained = load_model(run / "best.safetensors")
    # The initial weights the run started from (as train() seeds them), with BN statistics
    # estimated on training scans: BN's defaults would make it another function.
    untrained = untrained_reference(config, args.data / "train", config.train.seed)
    describers = {
        f"{args.model} (trained)": (model_describer(trained), None),
        f"{args.model} (untrained)": (model_describer(untrained), None),
        "solid": (handcrafted_describer(METHODS["solid"]), method_retriever(METHODS["solid"])),
        "scancontext": (handcrafted_describer(METHODS["scancontext"]),
                        method_retriever(METHODS["scancontext"])),
    }
    def evaluate_split(name: str, split: str, data: Path = args.data) -> object:
        describer, retriever = describers[name]
        world = "" if data == args.data else f"{data.name}_"
        cache = args.out / "descriptors" / f"{world}{split}" / name.replace(" ", "_")
        cache.mkdir(parents=True, exist_ok=True)
        return describe_and_evaluate(name, describer, retriever, data, cache, False, split)

    results, summary = {}, {}
    for name in describers:
        results[name] = evaluate_split(name, "test")
        summary[name] = {"test_mean_ar1": mean_ar1(results[name])}
    for name in ("solid", f"{args.model} (untrained)"):
        summary[name]["val_mean_ar1"] = mean_ar1(evaluate_split(name, "val"))
    train_place = training_place(args.data / "train", config.train.train_place)
    if train_place is not None:
        for name in describers:
            summary[name]["train_place_mean_ar1"] = mean_ar1(evaluate_place(
                describers[name], args.data / "train", train_place,
                config.train.train_place_stride, args.out / "descriptors" / "train_place" /
                name.replace(" ", "_")))
        summary["train_place"] = train_place
    worlds = {name: [summary[name]["test_mean_ar1"]] for name in describers}
    for data in args.extra_test:
        for name in describers:
            worlds[name].append(mean_ar1(evaluate_split(name, "test", data)))
            summary[name][f"{data.name}_test_mean_ar1"] = worlds[name][-1]
    if args.extra_test:
        for name in describers:
            summary[name]["all_worlds_test_mean_ar1"] = sum(worlds[name]) / len(worlds[name])
    epochs = _rows(run)
    summary["run"] = {"train_wall_s": round(train_s, 1), "train_cpu_s": round(train_cpu_s, 1),
                      "threads": torch.get_num_threads(), "overrides": args.set, "epochs": epochs}
    references = {"SOLID (val)": summary["solid"]["val_mean_ar1"]}
    if train_place is not None:
        references[f"Scan Context ({train_place})"] = summary["scancontext"][
            "train_place_mean_ar1"]
    plot_training_curves({args.model: run}, args.out / "curves.png", references)
    methods = {k: v for k, v in summary.items() if isinstance(v, dict) and "test_mean_ar1" in v}
    lines = ", ".join(f"{k} {v['test_mean_ar1']:.3f}" for k, v in methods.items())
    if train_place is not None:
        lines += f"\n\nmean AR@1 on the training place {train_place}: " + ", ".join(
            f"{k} {v['train_place_mean_ar1']:.3f}" for k, v in methods.items())
    (args.out / "table.md").write_text(table_markdown(results)
                                       + "\n\nmean AR@1 over the cells: " + lines)
    (args.out / "summary.json").write_text(json.dumps(summary, indent=1))
    print((args.out / "table.md").read_text())
    print(json.dumps({k: v for k, v in summary.items() if k not in ("run", "train_place")},
                     indent=1))
    curves = args.out / "curves.png"
    print(f"training: {train_s:.0f} s wall, {train_cpu_s:.0f} s CPU; curves: {curves}")


def evaluate_place(describer_retriever, root: Path, place: str, stride: int, cache: Path):
    """One place of a split (every ``stride``-th scan of each folder), descriptors cached."""
    from helios_lpr.config import HeliosConfig
    from helios_lpr.demo import cached_descriptors
    from helios_lpr.evaluation import evaluate
    from helios_lpr.io import load_location
    from helios_lpr.overlap import load_overlap
    from helios_lpr.training.validation import subsample_place

    describer, retriever = describer_retriever
    location = load_location(root, place)
    location, overlap = subsample_place(
        location, load_overlap(root / f"overlap_{place}.npz", location), stride)
    cache.mkdir(parents=True, exist_ok=True)
    desc = cached_descriptors(cache / f"descriptors_{place}_stride{stride}.npz", location,
                              describer, False)
    return evaluate(desc, overlap, location, HeliosConfig().eval, retriever=retriever)


def scaled_milestones(epochs: int) -> list[int]:
    """The paper's LR steps (x0.1 after epochs 40 and 70 of 80) at the same fractions of the run.

    Batch 32 is 64x noisier than the paper's 2048: at a constant 1e-3 the training loss stops
    falling after about 4 epochs of the demo data and rises again (docs/RESULTS.md 2).
    """
    return sorted({max(1, round(epochs * 40 / 80)), max(1, round(epochs * 70 / 80))})


def _rows(run: Path) -> list[dict]:
    import csv

    with (run / "metrics.csv").open() as handle:
        return list(csv.DictReader(handle))


if __name__ == "__main__":
    main()
