"""Early-training probe: validation AR@1 on several validation worlds every K optimiser steps.

`learning_check.py` validates once per epoch on one place, which jumps by up to 0.1 between epochs
(docs/RESULTS.md 2). This probe trains the same way (pair batches, the configured loss,
augmentation, Adam, one chunk per batch) and, every `--every` steps, scores the network on the
validation split of each `--val` dataset (mean AR@1 of its Table I cells), so short runs can be
compared on about three times more validation scans. Nothing is checkpointed; the test split is
never read.

    # validation worlds: the demo's own, plus the validation place of held-out seeds
    helios simulate --preset demo --seed 5 --places Riverside --out runs/demo_val5
    helios overlap runs/demo_val5/val --place Riverside \\
        --out runs/demo_val5/val/overlap_Riverside.npz
    python scripts/learning_probe.py run --data runs/demo/data --val runs/demo/data \\
        --val runs/demo_val5 --val runs/demo_val6 --steps 100 --every 20 --out probe.jsonl
    python scripts/learning_probe.py run ... --set 'model.overrides={"attention": "none"}' \\
        --out noattn.jsonl
    python scripts/learning_probe.py plot probe.jsonl noattn.jsonl --ref SOLID=0.520 --out probe.png

One JSON line per validation: step, mean training loss since the last line, AR@1 per world, mean.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path


def run(args: argparse.Namespace) -> None:
    import numpy as np
    import torch

    from helios_lpr.config import apply_overrides
    from helios_lpr.demo import get_preset, training_config
    from helios_lpr.model import build_model
    from helios_lpr.overlap.mining import PairIndex
    from helios_lpr.training.dataset import ScanStore, cache_tuples, tuples_path
    from helios_lpr.training.loop import TrainData, Trainer
    from helios_lpr.training.validation import SplitValidator

    config = apply_overrides(
        training_config(get_preset("demo"), args.model, args.seed),
        [f"train.batch_size={args.batch}", f"train.chunk_size={args.batch}",
         "train.milestones=[1000000]", *args.set],  # constant LR: steps, not epochs, are probed
    )
    train_root = args.data / "train"
    cache_tuples(train_root, config, progress=False)
    pairs = PairIndex.load(tuples_path(train_root, config.mining))
    scans = ScanStore(train_root, pairs.scan_paths, config.data.scale_m)
    cpu = torch.device("cpu")
    validators = [SplitValidator(d / "val", config, cpu) for d in args.val]
    torch.manual_seed(config.train.seed)  # the initial weights, as train() seeds them
    model = build_model(config.model.name, **config.model.overrides)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as scratch, args.out.open("w") as out:
        trainer = Trainer(model, config, TrainData(pairs, scans), scratch, None, False, cpu)
        start = time.perf_counter()

        def validate(step: int, losses: list[float]) -> None:
            worlds = [v(model)["val_ar1"] for v in validators]
            row = {"step": step, "loss": float(np.mean(losses)) if losses else None,
                   "val": worlds, "mean": float(np.mean(worlds)),
                   "wall_s": round(time.perf_counter() - start, 1)}
            out.write(json.dumps(row) + "\n")
            out.flush()
            print(json.dumps(row), flush=True)

        validate(0, [])
        step, losses = 0, []
        while step < args.steps:
            for batch in trainer.sampler:
                losses.append(trainer.train_step(batch)["loss"])
                step += 1
                if step % args.every == 0:
                    validate(step, losses[-args.every:])
                if step >= args.steps:
                    break
            if trainer.sampler.epoch_done:
                trainer.sampler.advance_epoch()


def plot(args: argparse.Namespace) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2))
    for path in args.files:
        rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
        ax.plot([r["step"] for r in rows], [r["mean"] for r in rows], marker="o", label=path.stem)
    for ref in args.ref:
        name, value = ref.split("=")
        ax.axhline(float(value), color="grey", linestyle="--", linewidth=1)
        ax.annotate(name, (0, float(value)), textcoords="offset points", xytext=(2, 3),
                    color="grey")
    ax.set_xlabel("optimiser step (batch 32)")
    ax.set_ylabel("validation AR@1, mean over worlds")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=120)
    print(f"wrote {args.out}")


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n")[0], epilog=__doc__.split("\n\n", 1)[1],
        formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("run", help="train and validate every --every steps")
    p.add_argument("--data", type=Path, required=True, help="dataset whose train/ is trained on")
    p.add_argument("--val", type=Path, action="append", required=True,
                   help="dataset whose val/ is a validation world (repeatable)")
    p.add_argument("--model", default="helios-s")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="config override, e.g. train.lr=3e-4 (repeatable)")
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--every", type=int, default=20)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, required=True, help="JSON-lines file to write")
    q = sub.add_parser("plot", help="draw the mean validation AR@1 of probe files")
    q.add_argument("files", type=Path, nargs="+")
    q.add_argument("--ref", action="append", default=[], metavar="NAME=AR1",
                   help="horizontal reference line (repeatable)")
    q.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    if args.command == "run":
        if args.steps < 1 or args.every < 1:
            parser.error("--steps and --every must be >= 1")
        run(args)
    else:
        plot(args)


if __name__ == "__main__":
    main()
