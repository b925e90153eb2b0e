"""onnxruntime's dense core against eager PyTorch, ms per scan on the inference benchmark's scans.

Per model: exports the core (random weights, torch seed 0; the core of ``fuse_for_inference``'s
copy, as ``helios export`` writes it) to a temporary file, then times, against that fused copy,
interleaved scan by scan at batch 1: the eager forward, eager ``describe_maps`` on prebuilt maps,
onnxruntime on the same maps (layout v1 arrays) and the whole ``OnnxDescriber`` path (build_maps,
arrays, onnxruntime). Prints medians and the largest |ORT - eager| of the descriptors.

    python benchmarks/onnx_core.py --threads 1 2 --models helios-s helios
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from helios_lpr.allocator import keep_freed_memory  # noqa: E402
from helios_lpr.deploy import export_model  # noqa: E402
from helios_lpr.deploy.layout import input_names, maps_arrays  # noqa: E402
from helios_lpr.model import build_model  # noqa: E402
from helios_lpr.model.fuse import fuse_for_inference  # noqa: E402
from inference import load_scans  # noqa: E402


def time_model(name: str, scans, threads: int, repeats: int, folder: Path) -> dict[str, float]:
    import onnxruntime as ort

    torch.manual_seed(0)
    model = build_model(name).eval()
    core = folder / f"{name}.onnx"
    if not core.exists():
        export_model(model, name, {}, core)  # writes the core of the fused copy
    model = fuse_for_inference(model)  # the eager network `helios describe` runs
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    # spinning workers would slow the eager torch runs interleaved with onnxruntime's 3-4x on two
    # cores (docs/EXPORT.md); OnnxDescriber keeps onnxruntime's default, which is faster there
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    session = ort.InferenceSession(str(core), options, ["CPUExecutionProvider"])
    torch.set_num_threads(threads)
    times: dict[str, list[float]] = {"eager": [], "eager maps+compute": [], "eager compute": [],
                                     "ort compute": [], "ort maps+compute": []}  # fmt: skip
    worst = 0.0
    clock = time.perf_counter
    with torch.inference_mode():
        for step in range(repeats + 1):
            for s in scans:
                t0 = clock()
                expected = model([s])
                t1 = clock()
                maps = model.build_maps([s])
                t2 = clock()
                model.describe_maps(maps)
                t3 = clock()
                arrays = maps_arrays(maps)
                feed = {n: arrays[n] for n in input_names()}
                t4 = clock()
                got = session.run(None, feed)[0]
                t5 = clock()
                if step == 0:  # warm-up
                    continue
                worst = max(worst, float(np.abs(got - expected.numpy()).max()))
                times["eager"].append(t1 - t0)
                times["eager maps+compute"].append(t3 - t1)
                times["eager compute"].append(t3 - t2)
                times["ort compute"].append(t5 - t4)
                times["ort maps+compute"].append((t2 - t1) + (t5 - t3))
    result = {k: 1000 * statistics.median(v) for k, v in times.items()}
    result["max |ort - eager|"] = worst
    return result


def table_fill(name: str, scans) -> str:
    """Share of real entries in each neighbour table of layout v1 (the dense core multiplies every
    entry, eager's grouped path the real ones only), min-max over the scans."""
    model = build_model(name).eval()
    fills: dict[str, list[float]] = {}
    with torch.inference_mode():
        for s in scans:
            arrays = maps_arrays(model.build_maps([s]))
            # "absent" is the row count of the table's input list (layout v1)
            inputs = {"stem": arrays["voxel_feats"].shape[0]}
            for lv in range(4):
                finer = arrays["voxel_feats"] if lv == 0 else arrays[f"subm{lv - 1}"]
                inputs[f"subm{lv}"] = arrays[f"subm{lv}"].shape[0]
                inputs[f"down{lv}"] = finer.shape[0]
            for key, n_in in inputs.items():
                fills.setdefault(key, []).append(float((arrays[key] < n_in).mean()))
    return ", ".join(f"{k} {min(v):.2f}-{max(v):.2f}" for k, v in fills.items())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--models", nargs="+", default=["helios-s", "helios"])
    args = parser.parse_args()
    keep_freed_memory()  # as the helios command does
    scans, names = load_scans(np.random.default_rng(0))
    print(f"scans: {', '.join(names)}")
    for name in args.models:
        print(f"{name:9s} table fill (real entries / slots): {table_fill(name, scans)}")
    with tempfile.TemporaryDirectory() as tmp:
        for threads in args.threads:
            for name in args.models:
                row = time_model(name, scans, threads, args.repeats, Path(tmp))
                text = ", ".join(f"{k} {v:.3g}" for k, v in row.items())
                print(f"{name:9s} {threads} thread(s), ms/scan median: {text}")


if __name__ == "__main__":
    main()
