"""How far a forward is from its matrix products: describe_maps time against the GEMM floor.

For each model and real sample, counts the FLOPs of every matrix product in ``describe_maps``
(``torch.utils.flop_counter``: mm, addmm, bmm, einsum's products) of the fused inference copy
(what ``helios describe`` runs), and divides them by the GFLOP/s of one large fp32 GEMM measured
in the same run, interleaved with the forwards. The quotient is the time the forward would take if
its products ran at that rate and everything else (gathers, scatters, elementwise work, the
dispatcher) were free. Prints ms per scan, the floor, and forward / floor; ``build_maps`` is not
part of either (``inference.py --maps`` times it).

    python benchmarks/gemm_floor.py                   # 2 threads, helios-s and helios
    python benchmarks/gemm_floor.py --threads 1 --models helios-s --repeats 20
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

sys.path.insert(0, str(Path(__file__).resolve().parent))
from helios_lpr.allocator import keep_freed_memory  # noqa: E402
from helios_lpr.model import build_model  # noqa: E402
from helios_lpr.model.fuse import fuse_for_inference  # noqa: E402
from inference import load_scans  # noqa: E402

GEMM_SIZE = 1024  # the reference product: (1024 x 1024) @ (1024 x 1024), fp32


def matmul_flops(model, maps) -> int:
    with FlopCounterMode(display=False) as counter:
        model.describe_maps(maps)
    return counter.get_total_flops()


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--models", nargs="+", default=["helios-s", "helios"])
    args = parser.parse_args()
    keep_freed_memory()
    torch.set_num_threads(args.threads)
    scans, names = load_scans(np.random.default_rng(0))
    gen = torch.Generator().manual_seed(0)
    a = torch.randn(GEMM_SIZE, GEMM_SIZE, generator=gen)
    b = torch.randn(GEMM_SIZE, GEMM_SIZE, generator=gen)
    out = torch.empty(GEMM_SIZE, GEMM_SIZE)
    gemm_flops = 2 * GEMM_SIZE**3
    print(f"threads {args.threads}, {args.repeats} repeats, torch {torch.__version__}")
    for name in args.models:
        torch.manual_seed(0)
        model = fuse_for_inference(build_model(name).eval())
        gemm_s: list[float] = []
        forward_s: dict[str, list[float]] = {n: [] for n in names}
        with torch.inference_mode():
            maps = {n: model.build_maps([s]) for n, s in zip(names, scans, strict=True)}
            flops = {n: matmul_flops(model, m) for n, m in maps.items()}
            for _ in range(args.repeats + 1):  # the first round warms up
                for n in names:
                    start = time.perf_counter()
                    torch.mm(a, b, out=out)
                    gemm_s.append(time.perf_counter() - start)
                    start = time.perf_counter()
                    model.describe_maps(maps[n])
                    forward_s[n].append(time.perf_counter() - start)
        rate = gemm_flops / statistics.median(gemm_s[len(names) :])  # FLOP/s
        print(f"{name}: reference GEMM {GEMM_SIZE}^3 at {rate / 1e9:.0f} GFLOP/s")
        for n in names:
            ms = 1000 * statistics.median(forward_s[n][1:])
            floor_ms = 1000 * flops[n] / rate
            print(
                f"  {n:28s} {flops[n] / 1e9:6.3f} GFLOP in products: floor {floor_ms:5.1f} ms, "
                f"describe_maps {ms:5.1f} ms, forward / floor {ms / floor_ms:4.1f} "
                f"(products {100 * floor_ms / ms:.0f} % of the time at the reference rate)"
            )


if __name__ == "__main__":
    main()
