"""One sparse conv in onnxruntime: the padded table (the core's form) against per-offset pair lists.

The exported core (deploy/core.py) gathers every slot of a conv's (N_out, K) neighbour table and
multiplies them all, 2-6x the products of the existing pairs. This probe exports one k3 conv of a
real scan's level-0 table (the Aeva sample, 64 -> 64 channels, random weights) three ways and
times them in onnxruntime, interleaved:

- ``padded``: one Gather of the table's rows, one MatMul (the core today);
- ``pairs + scatter``: pairs sorted by offset (``model.sparse._pairs``), one Gather, K MatMuls on
  slices whose bounds are an input, ScatterElements(add) into the outputs (``index_add`` exports as
  ScatterND, which onnxruntime summed wrongly for repeated rows: measured, and
  microsoft/onnxruntime#18048, #23396);
- ``pairs + gather-back``: the same products, summed by a Gather through an (N_out, K) table of
  pair positions and a ReduceSum instead of the scatter.

Prints ms per call (median), the ratio to ``padded`` and onnxruntime's time per operator of the
pair variants (its profiler), for 1 and 2 threads.

    python benchmarks/onnx_conv_pairs.py --repeats 50
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

sys.path.insert(0, str(Path(__file__).resolve().parent))
from helios_lpr.allocator import keep_freed_memory  # noqa: E402
from helios_lpr.model import build_model  # noqa: E402
from helios_lpr.model.sparse import _pairs  # noqa: E402
from inference import load_scans  # noqa: E402


class Padded(nn.Module):
    def __init__(self, weight: Tensor) -> None:
        super().__init__()
        self.weight = weight

    def forward(self, feats: Tensor, nbr: Tensor) -> Tensor:
        padded = torch.cat([feats, feats.new_zeros(1, feats.shape[1])])
        cols = padded.index_select(0, nbr.reshape(-1)).reshape(nbr.shape[0], -1)
        return cols @ self.weight.reshape(-1, self.weight.shape[2])


def _products(weight: Tensor, feats: Tensor, in_rows: Tensor, starts: Tensor) -> Tensor:
    """(P, C_out) products of the offset-sorted pairs; slice bounds read from ``starts``."""
    gathered = feats.index_select(0, in_rows)
    parts = []
    for k in range(weight.shape[0]):
        a, b = starts[k].item(), starts[k + 1].item()
        torch._check_is_size(a)
        torch._check(b >= a)
        torch._check(b <= gathered.shape[0])
        parts.append(gathered[a:b] @ weight[k])
    return torch.cat(parts)


class PairsScatter(nn.Module):
    def __init__(self, weight: Tensor) -> None:
        super().__init__()
        self.weight = weight

    def forward(self, feats, in_rows, out_rows, starts, out_like) -> Tensor:
        products = _products(self.weight, feats, in_rows, starts)
        index = out_rows[:, None].expand(-1, products.shape[1])
        out = products.new_zeros(out_like.shape[0], products.shape[1])
        return out.scatter_add(0, index, products)


class PairsGatherBack(nn.Module):
    def __init__(self, weight: Tensor) -> None:
        super().__init__()
        self.weight = weight

    def forward(self, feats, in_rows, starts, positions) -> Tensor:
        products = _products(self.weight, feats, in_rows, starts)
        padded = torch.cat([products, products.new_zeros(1, products.shape[1])])  # P = absent
        rows = padded.index_select(0, positions.reshape(-1))
        return rows.reshape(positions.shape[0], positions.shape[1], -1).sum(1)


def conv_inputs(rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Level-0 k3 table of the real Aeva sample (or the first scan the inference benchmark has)."""
    scans, names = load_scans(rng)
    aeva = "helipr_aeva/000000.bin"
    scan = scans[names.index(aeva)] if aeva in names else scans[0]
    model = build_model("helios-s").eval()
    with torch.no_grad():
        maps = model.build_maps([scan])
    nbr = maps.voxels.cache["parent_cache"]["subm3"]  # (N, 27) at stride 2
    n = nbr.shape[0]
    in_rows, out_rows, counts, _ = _pairs(nbr, n)
    starts = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    positions = np.full(nbr.shape, in_rows.numel(), dtype=np.int64)  # pair of (row, offset)
    offset = np.repeat(np.arange(nbr.shape[1]), counts)
    positions[out_rows.numpy(), offset] = np.arange(in_rows.numel())
    feats = rng.standard_normal((n, 64)).astype(np.float32)
    return {"feats": feats, "nbr": nbr.numpy(), "in_rows": in_rows.numpy(),
            "out_rows": out_rows.numpy(), "starts": starts, "positions": positions}  # fmt: skip


def export(module: nn.Module, inputs: dict[str, np.ndarray], names: list[str], path: Path) -> None:
    n, p = torch.export.Dim("n", min=2), torch.export.Dim("p", min=2)
    dims = {"feats": {0: n}, "nbr": {0: n}, "in_rows": {0: p}, "out_rows": {0: p},
            "starts": None, "positions": {0: n}, "out_like": {0: n}}  # fmt: skip
    args = tuple(torch.from_numpy(inputs[k]) for k in names)
    torch.onnx.export(module, args, str(path), input_names=names, dynamo=True,
                      dynamic_shapes=tuple(dims[k] for k in names), verbose=False)  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    args = parser.parse_args()
    import onnxruntime as ort

    keep_freed_memory()
    rng = np.random.default_rng(0)
    inputs = conv_inputs(rng)
    inputs["out_like"] = inputs["feats"]
    torch.manual_seed(0)
    weight = torch.randn(27, 64, 64) * 0.1
    scatter_inputs = ["feats", "in_rows", "out_rows", "starts", "out_like"]
    gather_inputs = ["feats", "in_rows", "starts", "positions"]
    variants = {
        "padded": (Padded(weight), ["feats", "nbr"]),
        "pairs + scatter": (PairsScatter(weight), scatter_inputs),
        "pairs + gather-back": (PairsGatherBack(weight), gather_inputs),
    }
    n, k = inputs["nbr"].shape
    print(f"level-0 k3 table: {n} voxels, {inputs['in_rows'].shape[0]} pairs of {n * k} slots "
          f"({inputs['in_rows'].shape[0] / (n * k):.0%} fill), 64 -> 64 channels")  # fmt: skip
    expected = Padded(weight)(torch.from_numpy(inputs["feats"]), torch.from_numpy(inputs["nbr"]))
    with tempfile.TemporaryDirectory() as folder:
        paths = {}
        for name, (module, names) in variants.items():
            paths[name] = Path(folder) / f"{name.replace(' ', '_')}.onnx"
            export(module, inputs, names, paths[name])
        for threads in args.threads:
            options = ort.SessionOptions()
            options.intra_op_num_threads = threads
            options.add_session_config_entry("session.intra_op.allow_spinning", "0")
            sessions = {v: ort.InferenceSession(str(paths[v]), options, ["CPUExecutionProvider"])
                        for v in variants}  # fmt: skip
            feeds = {v: {k: inputs[k] for k in variants[v][1]} for v in variants}
            times: dict[str, list[float]] = {v: [] for v in variants}
            for v in variants:
                got = sessions[v].run(None, feeds[v])[0]
                error = float(np.abs(got - expected.numpy()).max())
                print(f"{threads} thread(s), {v}: max |diff| to eager padded {error:.1e}")
            for _ in range(args.repeats):
                for v in variants:
                    start = time.perf_counter()
                    sessions[v].run(None, feeds[v])
                    times[v].append(1000 * (time.perf_counter() - start))
            base = statistics.median(times["padded"])
            for v in variants:
                ms = statistics.median(times[v])
                print(f"{threads} thread(s), {v}: {ms:.3f} ms per call, {ms / base:.2f}x padded")
            for v in ("pairs + scatter", "pairs + gather-back"):
                ops = operator_times(paths[v], feeds[v], threads)
                print(f"{threads} thread(s), {v}, ms per call by operator: {ops}")


def operator_times(path: Path, feeds: dict, threads: int, runs: int = 20) -> str:
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.enable_profiling = True
    options.profile_file_prefix = str(path.with_suffix(""))
    session = ort.InferenceSession(str(path), options, ["CPUExecutionProvider"])
    for _ in range(runs):
        session.run(None, feeds)
    events = json.loads(Path(session.end_profiling()).read_text())
    total: dict[str, float] = defaultdict(float)
    for event in events:
        if event.get("cat") == "Node" and event["name"].endswith("_kernel_time"):
            total[event["args"]["op_name"]] += event["dur"] / 1000 / runs
    top = sorted(total.items(), key=lambda item: -item[1])[:5]
    return ", ".join(f"{op} {ms:.2f}" for op, ms in top)


if __name__ == "__main__":
    main()
