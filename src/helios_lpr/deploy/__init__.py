"""Deployment: the network's dense core as ONNX, run by onnxruntime (docs/EXPORT.md).

``export_model(model, name, overrides, out)`` writes ``core.onnx`` (the features-to-descriptor
graph, every map an input; layout v1 in ``layout.py``) with the registry name and overrides in
its metadata. ``OnnxDescriber(path)`` describes clouds with it: the benchmark preprocessing, the
NumPy map builder (``numpy_maps.py``, equal to ``build_maps`` array by array; checked at export)
and one onnxruntime session, behind the ``describe(scans_m) -> (B, D)`` interface of
``helios_lpr.inference.describe``. Needs the ``onnx`` extra (onnx, onnxruntime, onnxscript).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np


def export_model(model: Any, name: str, overrides: dict[str, Any], out: str | Path) -> Path:
    """Write ``model``'s dense core to ``out`` (ONNX), traced on a synthetic scan.

    Raises ValueError when the core cannot reproduce ``model`` or the NumPy map builder
    (``numpy_maps``) does not reproduce its maps (another window configuration, say).
    """
    import torch

    from helios_lpr.deploy.core import check_exportable, export_onnx
    from helios_lpr.deploy.layout import input_names, maps_arrays
    from helios_lpr.deploy.numpy_maps import build_arrays

    check_exportable(model)
    cloud = _example_cloud()
    authors = bool(getattr(model, "keep_zero_points", False))
    with torch.no_grad():
        example = maps_arrays(model.eval().build_maps([torch.from_numpy(cloud)]))
    mine = build_arrays(cloud, authors)
    if any(not np.array_equal(example[n], mine[n]) for n in input_names()):
        raise ValueError(f"the maps of {name} {overrides} differ from the NumPy map builder's")
    metadata = {
        "model": name,
        "overrides": json.dumps(overrides),
        "format": "helios-lpr-core/1",
        "authors_compat": json.dumps(authors),
        "clusters": str(int(model.aggregator.clusters)),
    }
    from helios_lpr.model.fuse import fuse_for_inference

    # the core of the fused copy: BN, lateral and top convs folded (model/fuse.py), fewer products
    return export_onnx(fuse_for_inference(model), example, out, metadata)


def _example_cloud(n: int = 4000) -> np.ndarray:
    """(n, 3) float32 /100 units: a ground disc of 2-60 m radius with some height spread."""
    rng = np.random.default_rng(0)
    radius, angle = rng.uniform(0.02, 0.6, n), rng.uniform(-np.pi, np.pi, n)
    cloud = np.stack([radius * np.cos(angle), radius * np.sin(angle), rng.uniform(-0.02, 0.06, n)])
    return cloud.T.astype(np.float32)


class OnnxDescriber:
    """Descriptors of clouds in metres through an exported core: the NumPy map builder and one
    onnxruntime session (CPU by default); no network is built."""

    def __init__(self, path: str | Path, threads: int | None = None) -> None:
        import onnxruntime as ort

        from helios_lpr.deploy.numpy_maps import MAPS_LAYOUT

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
        self.authors_compat = json.loads(meta.get("authors_compat", "false"))
        self.clusters = int(meta.get("clusters", "0"))
        self.descriptor_dim = int(self.session.get_outputs()[0].shape[1])
        self.inputs = [i.name for i in self.session.get_inputs()]

    def describe_points(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) float32 benchmark-unit points of one scan -> (D,) descriptor."""
        from helios_lpr.deploy.numpy_maps import build_arrays

        arrays = build_arrays(points, self.authors_compat)
        voxels = arrays["subm1"].shape[0]  # at stride 4
        if self.authors_compat and voxels <= self.clusters:
            raise ValueError(  # the traced graph has no branch for the authors' SALAD padding
                f"the exported {self.name} core needs more than {self.clusters} stride-4 voxels, "
                f"the scan has {voxels}"
            )
        return self.session.run(None, {name: arrays[name] for name in self.inputs})[0][0]

    def describe(
        self,
        scans_m: Sequence[np.ndarray],
        preprocess: bool = True,
        rng: np.random.Generator | None = None,
        voxel_search: str = "linear",
    ) -> np.ndarray:
        """(B,) clouds (N_i, 3|4) in metres -> (B, D) float32, as ``inference.describe``."""
        from helios_lpr.io.model_input import to_model_input

        rng = np.random.default_rng(0) if rng is None else rng
        inputs = [to_model_input(s, rng, preprocess, voxel_search=voxel_search) for s in scans_m]
        if not inputs:
            return np.zeros((0, self.descriptor_dim), dtype=np.float32)
        return np.stack([self.describe_points(p) for p in inputs]).astype(np.float32)
