"""Ship a trained run as the package's "simhelipr" weights: fp16 weights-only safetensors and a
model card whose facts come from the run itself (issue 19).

Reads a `scripts/learning_check.py` output folder (OUT/run/ with best.safetensors, config.yaml,
metrics.csv, steps.csv; OUT/summary.json with the held-out results) and the training data's
dataset.json, and writes

    src/helios_lpr/weights/<model>-simhelipr.safetensors   (fp16, weights only, no optimizer state)
    src/helios_lpr/weights/<model>-simhelipr.md            (model card: facts, then --notes)
    docs/img/<model>-simhelipr_curves.png                  (the run's curves)

Example:

    python scripts/ship_weights.py --check runs/lc_hs_s0 --data runs/train4 \\
        --notes docs/model_card_notes.md
"""

from __future__ import annotations

import argparse
import csv
import json
import platform
import shutil
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def cpu_name() -> str:
    """The CPU model line of /proc/cpuinfo (platform.processor() is empty on Linux)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def card_facts(check: Path, data: Path, model: str, weights_file: Path, checkpoint: str = "best",
               summary_file: Path | None = None) -> str:
    """The model card's measured part, as markdown."""
    from helios_lpr.config import load_config

    run = check / "run"
    config = load_config(run / "config.yaml")
    manifest = json.loads((data / "dataset.json").read_text())
    summary = json.loads((summary_file or check / "summary.json").read_text())
    with (run / "metrics.csv").open() as handle:
        epochs = list(csv.DictReader(handle))
    with (run / "steps.csv").open() as handle:
        steps = sum(1 for _ in csv.DictReader(handle))
    best = max((r for r in epochs if r.get("val_ar1")), key=lambda r: float(r["val_ar1"]))
    written = set(manifest.get("places_written", []))
    split_of = {p["name"]: p["split"] for p in manifest["spec"]["places"] if p["name"] in written}
    train_places = ", ".join(n for n, split in split_of.items() if split == "train")
    val_places = ", ".join(n for n, split in split_of.items() if split == "val")
    untrained = epochs[0].get("val_ar1")  # an epoch-0 row only with train.val_before
    start = f"; untrained start {float(untrained):.3f}" if untrained else ""
    t = config.train
    lines = [
        f"# {model}, SimHeLiPR weights (`build_model(\"{model}\", weights=\"simhelipr\")`)",
        "",
        "## Facts (written by scripts/ship_weights.py from the run)",
        "",
        f"- File: `{weights_file.name}`, {weights_file.stat().st_size / 1e6:.2f} MB, fp16, "
        "weights only (no optimizer state); loads into the fp32 model.",
        f"- Training data: simulator version {manifest['simulator_version']}, preset "
        f"`{manifest['preset']}`, world seed {manifest['seed']}, training places {train_places}, "
        f"validation places {val_places or 'none'}.",
        f"- Recipe: loss `{config.loss.kind}`, batch {t.batch_size} (chunk {t.chunk_size}), Adam "
        f"lr {t.lr:g} (attention x{t.attention_lr_scale:g}), weight decay {t.weight_decay:g}, "
        f"LR x{t.gamma:g} after epochs {t.milestones}, {t.steps_per_epoch} steps per epoch, "
        f"budget {t.max_minutes} min, augmentation {'on' if t.augment else 'off'}, "
        f"training seed {t.seed}.",
        f"- Ran {steps} steps; best validation AR@1 {float(best['val_ar1']):.3f} at epoch "
        f"{best['epoch']}{' (shipped)' if checkpoint == 'best' else ''}{start}"
        + ("." if checkpoint == "best" else f"; shipped: the last checkpoint (step {steps})."),
        f"- Wall time {summary['run']['train_wall_s'] / 60:.1f} min, CPU time "
        f"{summary['run']['train_cpu_s'] / 60:.1f} min, {summary['run']['threads']} torch "
        f"thread(s), on {cpu_name()} ({platform.machine()}).",
        "",
        "Validation AR@1 per epoch (Vista, the preset's validation place): "
        + ", ".join(
            f"{r['epoch']}: {float(r['val_ar1']):.3f}" for r in epochs if r.get("val_ar1")
        ),
        "",
        "Test worlds (mean AR@1 over the Table I cells; held out, never trained or tuned on, "
        "except the training place's row):",
        "",
    ]
    # the methods' rows (summary also holds "run" and, with a training place, its name)
    methods = [m for m, v in summary.items() if m != "run" and isinstance(v, dict)]
    keys = [k for k in summary[methods[0]] if k.endswith("ar1")]
    lines.append("| measure | " + " | ".join(methods) + " |")
    lines.append("|---" * (1 + len(methods)) + "|")
    for key in keys:
        cells = [summary[m].get(key) for m in methods]
        label = key
        if key == "train_place_mean_ar1":  # not held out: say which training place, which scans
            label = (f"{key} ({summary['train_place']}, a training place, every "
                     f"{t.train_place_stride}th scan)")
        elif key.startswith("train_place"):
            label = f"{key} ({summary['train_place']}, a training place)"
        lines.append(
            f"| {label} | " + " | ".join("-" if c is None else f"{c:.3f}" for c in cells) + " |"
        )
    lines += ["", f"![curves](../../../docs/img/{model}-simhelipr_curves.png)", ""]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--check", type=Path, required=True, help="learning_check.py --out folder")
    parser.add_argument("--data", type=Path, required=True, help="the run's training data root")
    parser.add_argument("--model", default="helios-s")
    parser.add_argument("--notes", type=Path, help="markdown appended to the card")
    parser.add_argument("--checkpoint", choices=("best", "last"), default="best",
                        help="ship the run's best-validation or its last checkpoint")
    parser.add_argument("--summary", type=Path,
                        help="the results table of the shipped checkpoint (default: CHECK/summary."
                        "json, which learning_check.py writes for the best checkpoint)")
    args = parser.parse_args()

    from helios_lpr.model.registry import build_model
    from helios_lpr.model.weights import shipped_weights_path
    from helios_lpr.training.export import export_weights

    out = shipped_weights_path(args.model)
    out.parent.mkdir(parents=True, exist_ok=True)
    if args.checkpoint == "last" and args.summary is None:
        parser.error("--checkpoint last needs --summary (CHECK/summary.json is the best "
                     "checkpoint's)")
    export_weights(args.check / "run" / f"{args.checkpoint}.safetensors", out)
    build_model(args.model, weights="simhelipr")  # the shipped file loads into the model
    curves = REPO / "docs" / "img" / f"{args.model}-simhelipr_curves.png"
    shutil.copyfile(args.check / "curves.png", curves)
    card = card_facts(args.check, args.data, args.model, out, args.checkpoint, args.summary)
    if args.notes is not None:
        card += "\n" + args.notes.read_text()
    out.with_suffix(".md").write_text(card)
    print(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB) and {out.with_suffix('.md')}")


if __name__ == "__main__":
    main()
