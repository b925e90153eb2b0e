"""Training throughput: scans/s of one multistage step (stage 1 + loss + stage 3 + Adam), of the
single-pass step (the whole batch as one chunk) and of a forward-only pass, per model, for this
checkout and, in the same run, for a reference checkout (the code before a change) and for
data-parallel training with several single-thread processes.

    python benchmarks/training.py                                  # helios-s and helios, CPU
    git worktree add /tmp/base <commit before the change>
    python benchmarks/training.py --models helios-s --reference-src /tmp/base/src --ranks 2
    python benchmarks/training.py --batch 16 --chunk 8 --amp on    # force CPU bf16 autocast
    python benchmarks/training.py --batch 16 --chunk 8 --models helios-s --device cuda

Every variant runs in its own process (``--serve``, the network built once) and the parent
interleaves their steps, so a burst of load from other processes hits all of them alike; each
prints its scans/s (median over ``--repeats``) and the ratio to the reference (or to this
checkout's 1-process run for ``--ranks``). ``--clock cpu`` reports process CPU time instead of wall
time (robust on an oversubscribed machine; the sum over threads with more than one).
Scans: LiDAR-like synthetic clouds (64 rings, ground, walls), 8192 points in /100 units, or
`--data SPLIT_ROOT` to read benchmark scans of a split (first `--batch` scans of its tuples.npz).
Masks come from a synthetic overlap block (pairs of positives, a band of semi-positives).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO_SRC = Path(__file__).resolve().parents[1] / "src"
STEPS = ("forward", "multistage", "single")


def lidar_like_scan(rng: np.random.Generator, n: int = 8192) -> np.ndarray:
    """(n, 3) in /100 units: 64 rings, ground at -1.8 m, walls 10-90 m away by azimuth."""
    elevation = np.deg2rad(rng.choice(np.linspace(-25.0, 3.0, 64), n))
    azimuth = rng.uniform(-np.pi, np.pi, n)
    wall_m = 10.0 + 80.0 * (0.5 + 0.5 * np.sin(3 * azimuth + rng.uniform(0, 6)))
    ground_m = np.where(elevation < 0, 1.8 / np.tan(-np.minimum(elevation, -1e-3)), np.inf)
    r = np.minimum(wall_m, ground_m) + rng.normal(0, 0.05, n)
    xyz = np.stack(
        [
            r * np.cos(elevation) * np.cos(azimuth),
            r * np.cos(elevation) * np.sin(azimuth),
            r * np.sin(elevation),
        ],
        axis=1,
    )
    return (xyz / 100.0).astype(np.float32)


def scans_from(args: argparse.Namespace) -> list[np.ndarray]:
    if args.data is None:
        rng = np.random.default_rng(0)
        return [lidar_like_scan(rng) for _ in range(args.batch)]
    from helios_lpr.overlap.mining import PairIndex
    from helios_lpr.training.dataset import ScanStore

    index = PairIndex.load(f"{args.data}/tuples.npz")
    return ScanStore(args.data, index.scan_paths).load_many(range(args.batch))


def synthetic_masks(b: int):
    from helios_lpr.losses import masks_from_overlap

    ov = np.zeros((b, b), np.float32)
    for i in range(b):
        for j in range(b):
            gap = abs(i // 2 - j // 2)
            ov[i, j] = 1.0 if gap == 0 else (0.3 if gap == 1 else 0.0)
    return masks_from_overlap(ov, np.arange(b))


# ------------------------------------------------------------------------------------------------
# One variant in its own process: build once, then time the steps the parent asks for.


def serve(args: argparse.Namespace) -> None:
    """Read step names on stdin, answer "<wall_s> <cpu_s>" per step on stdout."""
    import torch

    from helios_lpr.config import LossConfig
    from helios_lpr.losses import build_loss
    from helios_lpr.model import build_model
    from helios_lpr.training.multistage import multistage_step

    torch.set_num_threads(args.threads)
    try:  # as the helios command does; code before helios_lpr.allocator keeps glibc's defaults
        from helios_lpr.allocator import keep_freed_memory

        keep_freed_memory()
    except ImportError:
        pass
    world, rank = int(os.environ.get("WORLD_SIZE", "1")), int(os.environ.get("RANK", "0"))
    if world > 1:
        import torch.distributed as dist

        dist.init_process_group("gloo")
    device = torch.device(args.device)
    torch.manual_seed(0)
    model = build_model(args.serve).to(device)
    if world > 1:  # the training loop's DDP wrapper (training.distributed.wrap)
        from helios_lpr.training import distributed

        model = distributed.wrap(model, device, distributed.current())
    scans = scans_from(args)
    share = np.array_split(np.arange(len(scans)), world)[rank]
    points = [torch.from_numpy(scans[i]).to(device) for i in share]
    masks = synthetic_masks(len(scans)).to(device)
    loss_fn = build_loss(LossConfig(kind="helios"))
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3, weight_decay=1e-4)
    amp = args.amp == "on"
    extra = {} if args.kernel_map_mb is None else {"kernel_map_bytes": args.kernel_map_mb << 20}

    def autocast():
        if not amp:
            return contextlib.nullcontext()
        return torch.autocast(device.type, dtype=torch.bfloat16)

    def sync() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    def forward() -> None:
        model.eval()
        with torch.no_grad(), autocast():
            for k in range(0, len(points), args.chunk):
                model(points[k : k + args.chunk])

    def step(chunk: int) -> None:
        model.train()
        optimizer.zero_grad(set_to_none=True)
        multistage_step(model, points, loss_fn, masks, chunk, autocast, **extra)
        optimizer.step()

    run = {
        "forward": forward,
        "multistage": lambda: step(args.chunk),
        "single": lambda: step(10**9),
    }
    for name in STEPS:  # warm-up (allocators, caches)
        run[name]()
    print("ready", flush=True)
    for line in sys.stdin:
        name = line.strip()
        sync()
        wall, cpu = time.perf_counter(), time.process_time()
        run[name]()
        sync()
        print(f"{time.perf_counter() - wall} {time.process_time() - cpu}", flush=True)


# ------------------------------------------------------------------------------------------------
# The parent: start the variants, interleave their steps, print the table.


class Variant:
    """A group of server processes (one per rank) measuring one configuration."""

    def __init__(self, label: str, args: argparse.Namespace, model: str, src: Path, ranks: int,
                 threads: int, amp: str, kernel_map_mb: int | None, port: int) -> None:
        self.label = label
        command = [sys.executable, __file__, "--serve", model, "--batch", str(args.batch),
                   "--chunk", str(args.chunk), "--threads", str(threads), "--device", args.device,
                   "--amp", amp]
        if kernel_map_mb is not None:
            command += ["--kernel-map-mb", str(kernel_map_mb)]
        if args.data is not None:
            command += ["--data", args.data]
        self.procs = []
        for rank in range(ranks):
            env = {**os.environ, "PYTHONPATH": str(src), "OMP_NUM_THREADS": str(threads),
                   "MKL_NUM_THREADS": str(threads), "WORLD_SIZE": str(ranks), "RANK": str(rank),
                   "LOCAL_RANK": str(rank), "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)}
            self.procs.append(subprocess.Popen(command, env=env, stdin=subprocess.PIPE,
                                               stdout=subprocess.PIPE, text=True))
        self.times: dict[str, list[tuple[float, float]]] = {s: [] for s in STEPS}

    def wait_ready(self) -> None:
        for proc in self.procs:
            line = proc.stdout.readline().strip()
            if line != "ready":
                raise RuntimeError(f"{self.label}: server did not start (got {line!r})")

    def measure(self, step: str) -> None:
        for proc in self.procs:
            proc.stdin.write(step + "\n")
            proc.stdin.flush()
        answers = [tuple(map(float, p.stdout.readline().split())) for p in self.procs]
        # The step ends when the slowest rank is done; CPU time is the sum over ranks.
        self.times[step].append((max(a[0] for a in answers), sum(a[1] for a in answers)))

    def scans_per_s(self, step: str, batch: int, clock: str) -> float:
        column = 0 if clock == "wall" else 1
        return batch / float(np.median([t[column] for t in self.times[step]]))

    def close(self) -> None:
        for proc in self.procs:
            proc.stdin.close()
            proc.wait()


def variants_for(model: str, args: argparse.Namespace) -> list[Variant]:
    port = 29600 + os.getpid() % 1000
    out = [Variant("this checkout", args, model, REPO_SRC, 1, args.threads, args.amp,
                   args.kernel_map_mb, port)]
    if args.reference_src is not None:
        out.append(Variant("reference", args, model, Path(args.reference_src), 1, args.threads,
                           "off", None, port + 1))
    if args.ranks > 1:
        out.append(Variant(f"{args.ranks} ranks x 1 thread", args, model, REPO_SRC, args.ranks, 1,
                           args.amp, args.kernel_map_mb, port + 2))
    for v in out:  # all servers warm up at the same time
        v.wait_ready()
    return out


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--models", nargs="+", default=["helios-s", "helios"])
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--chunk", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2, help="threads of the 1-process runs")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--data", default=None, help="split root with tuples.npz (optional)")
    parser.add_argument("--amp", choices=["on", "off"], default="off",
                        help="bf16 autocast in this checkout's runs (the reference runs fp32)")
    parser.add_argument("--kernel-map-mb", type=int, default=None,
                        help="kernel maps kept between the multistage passes (default: 1024; 0: "
                        "rebuilt, as before)")
    parser.add_argument("--reference-src", default=None,
                        help="src/ of another checkout to measure in the same run")
    parser.add_argument("--ranks", type=int, default=1,
                        help="also measure DDP with this many single-thread processes")
    parser.add_argument("--clock", choices=["wall", "cpu"], default="wall")
    parser.add_argument("--serve", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.serve is not None:
        serve(args)
        return
    print(f"device {args.device}, threads {args.threads}, batch {args.batch}, chunk {args.chunk}, "
          f"repeats {args.repeats}, amp {args.amp}, clock {args.clock}, "
          f"load average {os.getloadavg()[0]:.1f}")
    print("| model | variant | forward-only scans/s | multistage scans/s | single-pass scans/s "
          "| multistage ratio | single-pass ratio |")
    print("|---|---|---|---|---|---|---|")
    for model in args.models:
        variants = variants_for(model, args)
        try:
            for _ in range(args.repeats):
                for step in STEPS:
                    for v in variants:
                        v.measure(step)
        finally:
            for v in variants:
                v.close()
        base = variants[1] if args.reference_src is not None else variants[0]
        for v in variants:
            rate = {s: v.scans_per_s(s, args.batch, args.clock) for s in STEPS}
            ratio = {s: rate[s] / base.scans_per_s(s, args.batch, args.clock) for s in STEPS}
            print(f"| {model} | {v.label} | {rate['forward']:.2f} | {rate['multistage']:.2f} "
                  f"| {rate['single']:.2f} | {ratio['multistage']:.2f} | {ratio['single']:.2f} |")
    print(f"ratios: scans/s over the {'reference' if args.reference_src else 'this checkout'} run")


if __name__ == "__main__":
    main()
