"""Deployment: the network's dense core as ONNX, run by onnxruntime (docs/EXPORT.md).

``export_model(model, name, overrides, out)`` writes ``core.onnx`` (the features-to-descriptor
graph, every map an input; layout v1 in ``layout.py``) with the registry name and overrides in
its metadata. ``OnnxDescriber(path)`` describes clouds with it: the benchmark preprocessing, the
map builder (``build_maps`` of a network built from the metadata; its weights are not used) and
one onnxruntime session, behind the ``describe(scans_m) -> (B, D)`` interface of
``helios_lpr.inference.describe``. Needs the ``onnx`` extra (onnx, onnxruntime, onnxscript).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np


def export_model(model: Any, name: str, overrides: dict[str, Any], out: str | Path) -> Path:
    """Write ``model``'s dense core to ``out`` (ONNX), traced on a synthetic scan."""
    import torch

    from helios_lpr.deploy.core import check_exportable, export_onnx
    from helios_lpr.deploy.layout import maps_arrays

    check_exportable(model)
    rng = np.random.default_rng(0)
    radius = rng.uniform(0.02, 0.6, 4000)  # /100 units: 2-60 m
    angle = rng.uniform(-np.pi, np.pi, 4000)
    height = rng.uniform(-0.02, 0.06, 4000)
    cloud = np.stack([radius * np.cos(angle), radius * np.sin(angle), height], 1)
    with torch.no_grad():
        example = maps_arrays(model.eval().build_maps([torch.from_numpy(cloud.astype(np.float32))]))
    metadata = {"model": name, "overrides": json.dumps(overrides), "format": "helios-lpr-core/1"}
    return export_onnx(model, example, out, metadata)


class OnnxDescriber:
    """Descriptors of clouds in metres through an exported core (onnxruntime, CPU by default)."""

    def __init__(self, path: str | Path, threads: int | None = None) -> None:
        import onnxruntime as ort

        from helios_lpr.deploy.layout import MAPS_LAYOUT
        from helios_lpr.model import build_model

        path = Path(path)
        options = ort.SessionOptions()
        if threads is not None:
            options.intra_op_num_threads = threads
        try:
            self.session = ort.InferenceSession(str(path), options, ["CPUExecutionProvider"])
        except Exception as exc:  # noqa: BLE001 - onnxruntime raises its own kinds
            raise ValueError(f"core {path} cannot be loaded by onnxruntime: {exc}") from exc
        meta = self.session.get_modelmeta().custom_metadata_map
        if meta.get("maps_layout") != MAPS_LAYOUT:
            raise ValueError(f"core {path}: maps layout {meta.get('maps_layout')!r}, "
                             f"expected {MAPS_LAYOUT!r}")  # fmt: skip
        self.name, self.overrides = meta["model"], json.loads(meta.get("overrides", "{}"))
        self.maps_model = build_model(self.name, **self.overrides).eval()  # configuration only
        self.descriptor_dim = int(self.maps_model.descriptor_dim)
        self.inputs = [i.name for i in self.session.get_inputs()]

    def describe_points(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) float32 benchmark-unit points of one scan -> (D,) descriptor."""
        import torch

        from helios_lpr.deploy.layout import maps_arrays

        with torch.inference_mode():
            arrays = maps_arrays(self.maps_model.build_maps([torch.from_numpy(points)]))
        clusters = self.maps_model.aggregator.clusters
        if self.overrides.get("authors_compat") and arrays["subm1"].shape[0] <= clusters:
            raise ValueError(  # the traced graph has no branch for the authors' SALAD padding
                f"the exported {self.name} core needs more than {clusters} stride-4 voxels, the "
                f"scan has {arrays['subm1'].shape[0]}"
            )
        return self.session.run(None, {name: arrays[name] for name in self.inputs})[0][0]

    def describe(
        self,
        scans_m: Sequence[np.ndarray],
        preprocess: bool = True,
        rng: np.random.Generator | None = None,
    ) -> np.ndarray:
        """(B,) clouds (N_i, 3|4) in metres -> (B, D) float32, as ``inference.describe``."""
        from helios_lpr.inference import to_model_input

        rng = np.random.default_rng(0) if rng is None else rng
        inputs = [to_model_input(s, rng, preprocess) for s in scans_m]
        if not inputs:
            return np.zeros((0, self.descriptor_dim), dtype=np.float32)
        return np.stack([self.describe_points(p) for p in inputs]).astype(np.float32)
