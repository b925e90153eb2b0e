"""Inference time per 8192-point scan of helios-s and helios on CPU threads (or a CUDA GPU).

Measures, in the same run and on the same scans: the default sparse-conv algorithm ("auto":
gather-GEMM or grouped pairs), each fast algorithm alone, and the naive one-loop-per-kernel-offset
reference. Prints ms per scan (batch 1, median and min over repeats; algorithms interleaved), the
share of time in sparse convolutions (kernel maps included), attention and aggregation, the
ratio naive / auto, and fp32 against bf16 autocast (forced on, whatever the CPU: this machine's
``amp="auto"`` choice is printed) with the smallest descriptor cosine between the two.

    python benchmarks/inference.py          # 2 threads, the real samples if present, else synthetic
    python benchmarks/inference.py --threads 1 --repeats 10 --models helios-s
    python benchmarks/inference.py --device cuda       # on a GPU machine
    python benchmarks/inference.py --models helios-s --skip-naive --amp   # fp32 vs bf16
    python benchmarks/inference.py --skip-naive --maps   # build_maps apart from describe_maps
    python benchmarks/inference.py --skip-naive --reference da79599   # ratio to an older revision

Every run also times ``fuse_for_inference(model)`` (BN, lateral and top convs folded into their
neighbours: what ``helios describe`` and the place database run) against the unfused network.

``--reference REV`` loads REV's network beside this checkout's in the same process (its package
renamed, benchmarks/compare_inprocess.py) and times the two forwards interleaved scan by scan:
the ratio survives this machine's drift, which separate runs a minute apart do not.
"""

from __future__ import annotations

import argparse
import importlib
import statistics
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

from helios_lpr.inference import to_model_input
from helios_lpr.model import build_model
from helios_lpr.model.fuse import fuse_for_inference
from helios_lpr.model.quantize import quantize
from helios_lpr.model.sparse import (
    SparseConv,
    SparseConvTranspose,
    SparseTensor,
    down_map,
    set_conv_algorithm,
)

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"
# (file, format names to try: the CONTRACT.md spelling first, then the reader's short name)
SAMPLES = [
    ("helipr_avia/000000.bin", ("helipr-avia", "avia")),
    ("helipr_aeva/000000.bin", ("helipr-aeva", "aeva")),
    ("kitti/hdl64_000000.bin", ("kitti",)),
]


def synthetic_scan(rng: np.random.Generator, n: int = 8192, radius_m: float = 80.0) -> np.ndarray:
    """(n, 3) metres: ground, two building faces and poles around the sensor (a street)."""
    k = n // 3
    r = radius_m * np.sqrt(rng.uniform(0.005, 1, k))
    a = rng.uniform(-np.pi, np.pi, k)
    ground = np.stack([r * np.cos(a), r * np.sin(a), -1.8 + rng.normal(0, 0.05, k)], 1)
    t = rng.uniform(-radius_m, radius_m, k)
    side = rng.choice([-12.0, 15.0], k) + rng.normal(0, 0.1, k)
    walls = np.stack([t, side, rng.uniform(-1.8, 8, k)], 1)
    m = n - 2 * k
    centres = rng.uniform(-radius_m / 2, radius_m / 2, (20, 2))[rng.integers(0, 20, m)]
    poles = np.concatenate([centres + rng.normal(0, 0.3, (m, 2)), rng.uniform(-1.8, 8, (m, 1))], 1)
    return np.concatenate([ground, walls, poles])


def load_scans(rng: np.random.Generator) -> tuple[list[torch.Tensor], list[str]]:
    """Benchmark-unit inputs (8192 points each): real samples if readable, else 3 synthetic."""
    scans, names = [], []
    try:
        from helios_lpr.io import load_scan
    except ImportError:
        load_scan = None
    for rel, formats in SAMPLES:
        if load_scan is None or not (REAL / rel).is_file():
            continue
        for fmt in formats:
            try:
                scans.append(load_scan(REAL / rel, fmt))
                names.append(rel)
                break
            except ValueError:  # unknown format name or unreadable file: try the next name
                continue
    if not scans:
        scans = [synthetic_scan(rng) for _ in range(3)]
        names = [f"synthetic{i}" for i in range(3)]
    return [torch.from_numpy(to_model_input(s, rng)) for s in scans], names


class StageTimer:
    """Wall time inside modules of given kinds (forward pre/post hooks; outermost call only)."""

    def __init__(
        self, model: torch.nn.Module, kinds: dict[str, tuple[type, ...]], sync, clock
    ) -> None:
        self.totals: dict[str, float] = defaultdict(float)
        self._start: dict[int, float] = {}
        self._sync = sync
        self._clock = clock
        self._handles = []
        for module in model.modules():
            for name, types in kinds.items():
                if isinstance(module, types):
                    self._handles.append(module.register_forward_pre_hook(self._pre))
                    self._handles.append(module.register_forward_hook(self._post(name)))

    def _pre(self, module, args) -> None:
        self._sync()
        self._start[id(module)] = self._clock()

    def _post(self, name: str):
        def hook(module, args, output) -> None:
            self._sync()
            self.totals[name] += self._clock() - self._start.pop(id(module))

        return hook

    def remove(self) -> None:
        for h in self._handles:
            h.remove()


def time_algorithms(
    model, scans, algorithms, repeats: int, sync, clock=time.perf_counter
) -> dict[str, tuple[float, float]]:
    """(median, min) ms per scan for each algorithm, batch 1.

    The algorithms are interleaved scan by scan, so a burst of load from other processes hits all of
    them alike; one warm-up pass first.
    """
    times: dict[str, list[float]] = {a: [] for a in algorithms}
    with torch.inference_mode():
        for algorithm in algorithms:
            set_conv_algorithm(model, algorithm)
            for s in scans:
                model([s])
        for _ in range(repeats):
            for s in scans:
                for algorithm in algorithms:
                    set_conv_algorithm(model, algorithm)
                    sync()
                    start = clock()
                    model([s])
                    sync()
                    times[algorithm].append(1000 * (clock() - start))
    set_conv_algorithm(model, "auto")
    return {a: (statistics.median(t), min(t)) for a, t in times.items()}


def time_amp(model, scans, repeats: int, sync, clock=time.perf_counter) -> dict[str, float]:
    """fp32 vs bf16 autocast, interleaved scan by scan: median ms per scan of each, and the
    smallest cosine between a scan's fp32 and bf16 descriptors."""
    device_type = scans[0].device.type
    times: dict[str, list[float]] = {"fp32": [], "bf16": []}
    cosines = []

    def run(precision: str, s: torch.Tensor) -> torch.Tensor:
        if precision == "fp32":
            return model([s]).float()
        with torch.autocast(device_type, dtype=torch.bfloat16):
            return model([s]).float()

    with torch.inference_mode():
        for s in scans:  # warm-up
            run("fp32", s), run("bf16", s)
        for _ in range(repeats):
            for s in scans:
                out = {}
                for precision in times:
                    sync()
                    start = clock()
                    out[precision] = run(precision, s)
                    sync()
                    times[precision].append(1000 * (clock() - start))
                cosines.append(float(torch.nn.functional.cosine_similarity(*out.values())[0]))
    return {**{p: statistics.median(t) for p, t in times.items()}, "cosine_min": min(cosines)}


def time_maps(model, scans, repeats: int, sync, clock=time.perf_counter) -> dict[str, float]:
    """Median ms per scan of build_maps (all data-dependent work), describe_maps (features only)
    and the whole forward, interleaved scan by scan."""
    times: dict[str, list[float]] = {"maps": [], "compute": [], "forward": []}
    with torch.inference_mode():
        for s in scans:  # warm-up
            model.describe_maps(model.build_maps([s]))
        for _ in range(repeats):
            for s in scans:
                sync()
                start = clock()
                maps = model.build_maps([s])
                sync()
                middle = clock()
                model.describe_maps(maps)
                sync()
                end = clock()
                model([s])
                sync()
                times["maps"].append(1000 * (middle - start))
                times["compute"].append(1000 * (end - middle))
                times["forward"].append(1000 * (clock() - end))
    return {k: statistics.median(t) for k, t in times.items()}


def maps_summary(t: dict[str, float]) -> str:
    share = 100 * t["maps"] / (t["maps"] + t["compute"])
    return (
        f"build_maps {t['maps']:.1f} ms + describe_maps {t['compute']:.1f} ms (map builder "
        f"{share:.0f} %); forward {t['forward']:.1f} ms"
    )


def stage_shares(model, scans, sync, clock=time.perf_counter) -> dict[str, float]:
    from helios_lpr.model.aggregation import SALAD
    from helios_lpr.model.attention import LocalSphericalAttention

    kinds = {
        "sparse conv": (SparseConv, SparseConvTranspose),
        "attention": (LocalSphericalAttention,),
        "aggregation": (SALAD,),
    }
    timer = StageTimer(model, kinds, sync, clock)
    with torch.inference_mode():
        start = clock()
        for s in scans:
            model([s])
        sync()
        total = clock() - start
    timer.remove()
    return {name: timer.totals[name] / total for name in kinds}


def apply_allocator(choice: str) -> str:
    """Tune glibc's allocator as ``helios`` does, unless ``choice`` is "system" or the code
    measured predates ``helios_lpr.allocator`` -> which one runs."""
    if choice == "system":
        return "system"
    try:
        from helios_lpr.allocator import keep_freed_memory
    except ImportError:
        return "system (this code has no helios_lpr.allocator)"
    return "tuned" if keep_freed_memory() else "system (not glibc, or HELIOS_MALLOC=system)"


def extract_reference(rev: str, folder: str) -> tuple[str, str]:
    """(rev, package name) of ``rev``'s src/helios_lpr importable from ``folder``."""
    from compare_inprocess import extract

    package = extract(rev, Path(folder))
    sys.path.insert(0, folder)
    return rev, package


def fused_against_unfused(model, fused, scans, repeats: int) -> str:
    """``fused`` = ``fuse_for_inference(model)`` (what ``helios describe`` and the place database
    run) interleaved with ``model`` scan by scan: medians, same-scan ratio, smallest cosine."""
    from compare_inprocess import interleave

    times = interleave({"unfused": model, "fused": fused}, scans, repeats)
    ratio = statistics.median(
        a / b for a, b in zip(times["fused"], times["unfused"], strict=True)
    )
    with torch.inference_mode():
        cosine = min(
            float(torch.nn.functional.cosine_similarity(fused([s]), model([s]))[0]) for s in scans
        )
    return (
        f"fused (BN, lateral and top convs folded): {statistics.median(times['fused']):.1f} ms "
        f"against unfused {statistics.median(times['unfused']):.1f} ms, same-scan ratio "
        f"{ratio:.3f}; descriptor cosine >= {cosine:.7f}"
    )


def against_reference(
    model, fused, name: str, reference: tuple[str, str], args, scans
) -> str:
    """Interleaved forwards of the reference revision's ``name``, ``model`` and its fused copy
    ``fused`` (same seed)."""
    from compare_inprocess import interleave

    rev, package = reference
    torch.manual_seed(0)
    theirs = importlib.import_module(f"{package}.model").build_model(name).eval()
    times = interleave({rev: theirs, "this": model, "fused": fused}, scans, args.repeats)

    def ratio(label: str) -> float:
        return statistics.median(a / b for a, b in zip(times[label], times[rev], strict=True))

    with torch.inference_mode():
        cosine = min(
            float(torch.nn.functional.cosine_similarity(m([s]), theirs([s]))[0])
            for s in scans
            for m in (model, fused)
        )
    ours, old = statistics.median(times["this"]), statistics.median(times[rev])
    return (
        f"against {rev} in this process (interleaved, wall): this {ours:.1f} ms, fused "
        f"{statistics.median(times['fused']):.1f} ms, {rev} {old:.1f} ms; same-scan ratio "
        f"{ratio('this'):.3f} (fused {ratio('fused'):.3f}); descriptor cosine >= {cosine:.7f}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--models", nargs="+", default=["helios-s", "helios"])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--skip-naive", action="store_true", help="only the fast algorithms")
    parser.add_argument("--amp", action="store_true", help="also time bf16 autocast against fp32")
    parser.add_argument(
        "--maps", action="store_true", help="also time build_maps apart from describe_maps"
    )
    parser.add_argument(
        "--clock",
        choices=["wall", "cpu"],
        default="wall",
        help="wall clock, or process CPU time (robust on an oversubscribed machine; = wall on an "
        "idle one with 1 thread, the sum over threads with more)",
    )
    parser.add_argument(
        "--malloc",
        choices=["tuned", "system"],
        default="tuned",
        help="tuned: helios_lpr.allocator.keep_freed_memory() as the helios command does (where "
        "the code measured has it); system: glibc's defaults",
    )
    parser.add_argument(
        "--reference",
        metavar="REV",
        help="also time git revision REV's network interleaved with this checkout's, in this "
        "process (CPU), and print the same-scan ratio and the smallest descriptor cosine",
    )
    args = parser.parse_args()
    allocator = apply_allocator(args.malloc)
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    clock = time.process_time if args.clock == "cpu" else time.perf_counter
    rng = np.random.default_rng(0)
    scans, names = load_scans(rng)
    scans = [s.to(device) for s in scans]
    print(
        f"device {device}, threads {torch.get_num_threads()}, clock {args.clock}, "
        f"allocator {allocator}, scans: {', '.join(names)}"
    )
    voxels = []
    for s in scans:
        x = quantize([s])
        counts = [x.coords.shape[0]]
        for _ in range(4):
            x = SparseTensor(down_map(x).parent_coords, x.feats[:0], 2 * x.stride, 1)
            counts.append(x.coords.shape[0])
        voxels.append(" / ".join(map(str, counts)))
    print(f"voxels at strides 1 / 2 / 4 / 8 / 16: {'; '.join(voxels)}")
    algorithms = ["auto", "gemm", "grouped"] + ([] if args.skip_naive else ["naive"])
    folder = tempfile.TemporaryDirectory() if args.reference else None
    reference = extract_reference(args.reference, folder.name) if folder else None
    for name in args.models:
        torch.manual_seed(0)
        model = build_model(name).to(device).eval()
        row = time_algorithms(model, scans, algorithms, args.repeats, sync, clock)
        shares = stage_shares(model, scans, sync, clock)
        timings = ", ".join(f"{a} {med:.1f} (min {low:.1f})" for a, (med, low) in row.items())
        share_text = ", ".join(f"{k} {100 * v:.0f} %" for k, v in shares.items())
        print(f"{name:9s} ms/scan median (min): {timings}")
        print(f"{'':9s} share of the auto run: {share_text}")
        if "naive" in row:
            med = row["naive"][0] / row["auto"][0]
            low = row["naive"][1] / row["auto"][1]
            print(f"{'':9s} ratio naive / auto: {med:.2f}x median, {low:.2f}x min")
        if args.maps:
            print(f"{'':9s} {maps_summary(time_maps(model, scans, args.repeats, sync, clock))}")
        fused = fuse_for_inference(model)
        if device.type == "cpu" and args.clock == "wall":
            print(f"{'':9s} {fused_against_unfused(model, fused, scans, args.repeats)}")
        if reference is not None:
            print(f"{'':9s} {against_reference(model, fused, name, reference, args, scans)}")
        if args.amp:
            from helios_lpr.model.precision import amp_enabled

            amp = time_amp(model, scans, args.repeats, sync, clock)
            print(
                f"{'':9s} fp32 {amp['fp32']:.1f} ms, bf16 autocast {amp['bf16']:.1f} ms "
                f"(ratio fp32 / bf16 {amp['fp32'] / amp['bf16']:.2f}x), descriptor cosine >= "
                f"{amp['cosine_min']:.5f}; amp='auto' here: {amp_enabled('auto', device)}"
            )


if __name__ == "__main__":
    main()
