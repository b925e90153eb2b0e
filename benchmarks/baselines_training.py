"""Forward and training (forward + backward) time per scan of the learned baselines, one run, CPU.

Every model gets the same batch of ``--scans`` real scans from the benchmark layout (default
``runs/demo/data/train/*/LiDAR/*.bin``, taken evenly over the sorted files so that several sensors
appear), loaded as training does (``ScanStore``: xyz in /100 units, float32). Per model and repeat:

- ``fwd``: eval mode, ``torch.no_grad()``, one forward of the batch;
- ``train``: train mode, forward with a graph, a scalar loss (the descriptors projected on fixed
  random weights), backward.

Models are timed round-robin (every model once per repeat, in turn) after one warm-up call each, so
that load changes on a shared machine hit all of them alike. Prints the median and minimum ms per
scan and the ratios of the medians to the reference model measured in the same run (default
HeLiOS-S). ``--flops`` adds the matrix-product GFLOP per scan of both modes (counted once by
``torch.utils.flop_counter.FlopCounterMode``: mm, addmm, bmm, einsum, ...; elementwise ops are not
counted) and the rate they ran at, which shows how much of a model's time is arithmetic::

    OMP_NUM_THREADS=1 python benchmarks/baselines_training.py --scans 4 --repeats 2
    OMP_NUM_THREADS=1 python benchmarks/baselines_training.py --models helios-s,logg3d --flops

One thread by default: on a machine whose cores are busy with other work, two intra-op threads
made every model 8-30x slower here (the threads wait on each other), far more than any kernel.
"""

from __future__ import annotations

import argparse
import glob
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from helios_lpr.model import build_model

DEFAULT_MODELS = "helios-s,minkloc3dv2,pointnetvlad,logg3d,casspr,crossloc3d"
DEFAULT_DATA = "runs/demo/data/train/*/LiDAR/*.bin"


def load_batch(pattern: str, count: int) -> list[torch.Tensor]:
    """``count`` scans spread evenly over the sorted files matching ``pattern`` (/100 units)."""
    from helios_lpr.training.dataset import ScanStore

    files = sorted(glob.glob(pattern))
    if len(files) < count:
        raise SystemExit(f"{pattern!r}: {len(files)} files, need {count}")
    picks = [files[i] for i in np.linspace(0, len(files) - 1, count).round().astype(int)]
    store = ScanStore(Path("/"), [str(Path(p).resolve()) for p in picks])
    return [torch.from_numpy(np.ascontiguousarray(s)) for s in store.load_many(range(count))]


def runners(name: str) -> dict[str, Callable[[list[torch.Tensor]], None]]:
    torch.manual_seed(0)
    model = build_model(name)

    def forward(points: list[torch.Tensor]) -> None:
        model.eval()
        with torch.no_grad():
            model(points)

    def train(points: list[torch.Tensor]) -> None:
        model.train()
        model.zero_grad(set_to_none=True)
        out = model(points)
        weights = torch.randn(out.shape, generator=torch.Generator().manual_seed(0))
        (out * weights.to(out.device)).sum().backward()

    def forward_graph(points: list[torch.Tensor]) -> None:
        # The forward's products, counted with grad enabled: FlopCounterMode's module tracker
        # fails under no_grad on some models (parameters used through views); same FLOPs.
        model.eval()
        model(points)

    return {"fwd": forward, "train": train, "fwd_count": forward_graph}


def count_gflop(run: Callable[[list[torch.Tensor]], None], points: list[torch.Tensor]) -> float:
    """Matrix-product GFLOP of one call (FlopCounterMode; custom autograd functions included)."""
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    with counter:
        run(points)
    return counter.get_total_flops() / 1e9


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--scans", type=int, default=4, help="scans per batch")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--models", default=DEFAULT_MODELS)
    parser.add_argument("--reference", default="helios-s")
    parser.add_argument("--data", default=DEFAULT_DATA, help="glob of benchmark .bin scans")
    parser.add_argument("--flops", action="store_true", help="also count GFLOP per scan")
    args = parser.parse_args()

    torch.set_num_threads(args.threads)
    names = args.models.split(",")
    if args.reference not in names:
        names.insert(0, args.reference)
    points = load_batch(args.data, args.scans)
    runs = {name: runners(name) for name in names}
    times: dict[tuple[str, str], list[float]] = {}
    modes = ("fwd", "train")
    for name in names:  # warm-up
        for mode in modes:
            runs[name][mode](points)
            times[name, mode] = []
    for _ in range(args.repeats):
        for name in names:
            for mode in modes:
                start = time.perf_counter()
                runs[name][mode](points)
                times[name, mode].append(1e3 * (time.perf_counter() - start) / len(points))
    print(
        f"threads={args.threads} scans={args.scans} repeats={args.repeats} "
        f"points/scan={[len(p) for p in points]} reference={args.reference}"
    )
    header = (
        f"{'model':<14}{'fwd ms/scan':>12}{'min':>9}{'x ref':>8}"
        f"{'train ms/scan':>15}{'min':>9}{'x ref':>8}"
    )
    if args.flops:
        header += f"{'fwd GF/scan':>13}{'GF/s':>7}{'train GF/scan':>15}{'GF/s':>7}"
    print(header)
    ref = {mode: statistics.median(times[args.reference, mode]) for mode in modes}
    for name in names:
        row = f"{name:<14}"
        for mode, width in (("fwd", 12), ("train", 15)):
            med, low = statistics.median(times[name, mode]), min(times[name, mode])
            row += f"{med:>{width}.1f}{low:>9.1f}{med / ref[mode]:>8.2f}"
        if args.flops:
            for mode, width in (("fwd", 13), ("train", 15)):
                counted = runs[name]["fwd_count" if mode == "fwd" else mode]
                gflop = count_gflop(counted, points) / len(points)
                rate = gflop / (min(times[name, mode]) / 1e3)
                row += f"{gflop:>{width}.2f}{rate:>7.1f}"
        print(row)


if __name__ == "__main__":
    main()
