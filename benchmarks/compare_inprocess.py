"""Inference ms per scan of earlier revisions against this checkout, interleaved in one process.

Each revision's ``src/helios_lpr`` is extracted (``git archive``) into a temporary folder under
another package name (``helios_r_<rev>``, every ``helios_lpr`` in its sources renamed), so all of
them load side by side with this checkout's ``helios_lpr``. Their networks (same registry name,
same torch seed) then describe the inference benchmark's scans in turn, scan by scan: a change
of the machine's speed hits every revision alike, which separate processes a minute apart do not
(this 2-core machine drifted by up to 2x within minutes; docs/BENCHMARKS.md). Prints per revision
the median ms per scan, the median per scan file, the median of the same-scan ratios to the first
revision, and the largest |descriptor - this checkout's|.

The allocator is the process's (this checkout's ``keep_freed_memory``, for all revisions alike),
so this measures the code, not glibc's settings (``compare_revision.sh`` measures both).

    python benchmarks/compare_inprocess.py da79599 33a4c57 --threads 2 --models helios-s helios
"""

from __future__ import annotations

import argparse
import importlib
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from helios_lpr.allocator import keep_freed_memory  # noqa: E402
from inference import load_scans  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def extract(rev: str, folder: Path) -> str:
    """``rev``'s src/helios_lpr as package ``helios_r_<rev>`` under ``folder`` -> its name."""
    name = "helios_r_" + "".join(c if c.isalnum() else "_" for c in rev)
    archive = subprocess.run(
        ["git", "-C", str(REPO), "archive", rev, "src/helios_lpr"], capture_output=True, check=True
    ).stdout
    subprocess.run(["tar", "-x", "-C", str(folder)], input=archive, check=True)
    (folder / "src" / "helios_lpr").rename(folder / name)
    for path in (folder / name).rglob("*.py"):
        path.write_text(path.read_text().replace("helios_lpr", name))
    return name


def interleave(models: dict, scans: list[torch.Tensor], repeats: int) -> dict[str, list[float]]:
    """ms of ``model([scan])`` per revision, revisions in turn for every scan and repeat."""
    times: dict[str, list[float]] = {label: [] for label in models}
    with torch.inference_mode():
        for model in models.values():  # warm-up
            for s in scans:
                model([s])
        for _ in range(repeats):
            for s in scans:
                for label, model in models.items():
                    start = time.perf_counter()
                    model([s])
                    times[label].append(1000 * (time.perf_counter() - start))
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("revisions", nargs="+", help="git revisions to compare with this checkout")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--models", nargs="+", default=["helios-s", "helios"])
    args = parser.parse_args()
    keep_freed_memory()
    torch.set_num_threads(args.threads)
    scans, names = load_scans(np.random.default_rng(0))
    print(f"threads {args.threads}, {args.repeats} repeats, scans: {', '.join(names)}")
    with tempfile.TemporaryDirectory() as folder:
        packages = {rev: extract(rev, Path(folder)) for rev in args.revisions}
        sys.path.insert(0, folder)
        packages["this checkout"] = "helios_lpr"
        for name in args.models:
            models = {}
            for label, package in packages.items():
                torch.manual_seed(0)
                models[label] = importlib.import_module(f"{package}.model").build_model(name).eval()
            with torch.inference_mode():
                ours = torch.cat([models["this checkout"]([s]) for s in scans])
                diffs = {k: float((torch.cat([m([s]) for s in scans]) - ours).abs().max())
                         for k, m in models.items()}  # fmt: skip
            times = interleave(models, scans, args.repeats)
            first = times[args.revisions[0]]
            for label, t in times.items():
                ratio = statistics.median(a / b for a, b in zip(t, first, strict=True))
                per_scan = [statistics.median(t[i :: len(scans)]) for i in range(len(scans))]
                print(
                    f"{name:9s} {label:14s} median {statistics.median(t):5.1f} ms/scan "
                    f"(per scan {', '.join(f'{x:.1f}' for x in per_scan)}), "
                    f"ratio to {args.revisions[0]} {ratio:.3f}, "
                    f"max |descriptor - this checkout's| {diffs[label]:.1e}"
                )


if __name__ == "__main__":
    main()
