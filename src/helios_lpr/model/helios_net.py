"""HeLiOS: quantise -> sparse FPN with local spherical attention -> SALAD (+ GeM token)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import torch
from torch import nn

from helios_lpr.model.backbone import MinkFPN
from helios_lpr.model.quantize import QUANTIZATION_STEP, quantize
from helios_lpr.model.sparse import KernelMapStore

if TYPE_CHECKING:  # pragma: no cover
    from helios_lpr.model.maps import Maps


class HeliosNet(nn.Module):
    """Place-recognition network on benchmark-unit clouds.

    ``forward(points)``: (B,) list of (N_i, 3|4) float32 tensors in /100 units -> (B,
    descriptor_dim). ``aggregator`` maps (N, C) stride-4 features, (N,) scan index and B to (B,
    descriptor_dim). ``keep_zero_points``: quantise points at exactly (0, 0, 0) too (the authors'
    quantiser; ours drops them, NETWORK.md bug 7).
    """

    def __init__(
        self,
        backbone: MinkFPN,
        aggregator: nn.Module,
        descriptor_dim: int,
        quantization_step: float = QUANTIZATION_STEP,
        keep_zero_points: bool = False,
    ) -> None:
        super().__init__()
        self.keep_zero_points = keep_zero_points
        self.backbone = backbone
        self.aggregator = aggregator
        self.descriptor_dim = int(descriptor_dim)
        self.quantization_step = float(quantization_step)
        # Set by training.multistage while a step re-forwards its chunks (not part of the state).
        self.kernel_maps: KernelMapStore | None = None

    def build_maps(self, points: list[torch.Tensor]) -> Maps:
        """All data-dependent work of a forward (voxels, kernel and down/up maps, window plans);
        ``describe_maps`` then computes features only (helios_lpr.model.maps)."""
        from helios_lpr.model.maps import build_maps

        return build_maps(self, points)

    def describe_maps(self, maps: Maps) -> torch.Tensor:
        """(B, descriptor_dim) descriptors from ``build_maps``' result; equal to ``forward``."""
        from helios_lpr.model.maps import describe_maps

        return self._checked(describe_maps(self, maps), maps.batch_size)

    def _checked(self, descriptors: torch.Tensor, batch_size: int) -> torch.Tensor:
        if descriptors.shape != (batch_size, self.descriptor_dim):
            raise RuntimeError(
                f"aggregator returned shape {tuple(descriptors.shape)}, expected "
                f"({batch_size}, {self.descriptor_dim})"
            )
        return descriptors

    def forward(self, points: list[torch.Tensor]) -> torch.Tensor:
        device = next(self.parameters()).device
        voxels = quantize(
            points, self.quantization_step, device=device, keep_zero_points=self.keep_zero_points
        )
        if self.kernel_maps is not None:  # reuse the kernel maps of an earlier pass over the voxels
            voxels = self.kernel_maps.attach(voxels)
        features = self.backbone(voxels)  # (N4, 256) at stride 4
        descriptors = self.aggregator(features.feats, features.batch_index, features.batch_size)
        return self._checked(descriptors, len(points))


def build_salad(
    channels: int, num_clusters: int, cluster_dim: int, token_dim: int, **kwargs: Any
) -> nn.Module:
    """SALAD with a GeM + MLP global token when ``token_dim`` > 0 (e = 0: neither is built)."""
    from helios_lpr.model.aggregation import SALAD

    return SALAD(
        in_channels=channels,
        clusters=num_clusters,
        cluster_dim=cluster_dim,
        token_dim=token_dim,
        **kwargs,
    )


def build_helios(
    num_clusters: int = 64,
    cluster_dim: int = 128,
    token_dim: int = 256,
    block: str = "sphereformer",
    attention: str = "local+expansion",
    planes: tuple[int, ...] = (64, 128, 64, 32),
    layers: tuple[int, ...] = (1, 1, 1, 1),
    feature_size: int = 256,
    conv0_kernel_size: int = 5,
    quantization_step: float = QUANTIZATION_STEP,
    attention_kwargs: dict[str, Any] | None = None,
    attention_residual: bool = False,
    aggregation_kwargs: dict[str, Any] | None = None,
    authors_compat: bool = False,
    norm: str = "batch",
) -> HeliosNet:
    """HeLiOS with SALAD (m = num_clusters, l = cluster_dim, e = token_dim) -> m l + e dims.

    authors_compat=True: the authors' inference behaviour for weights converted from their
    checkpoints (``helios convert-weights``): attention windows anchored at each scan's minimum,
    theta not wrapped, zero points kept, SALAD's zero padding of scans with fewer than m voxels
    (NETWORK.md 10, bugs 3, 4, 7, 2 at batch 1). Per scan, as their batch-1 evaluation; the
    descriptors stay independent of the batch.

    norm: "batch" (the paper's BatchNorm over the batch's voxels) or "scan" (each scan's own
    voxels, no running statistics: model.sparse.SparseScanNorm; not the paper's network).
    """
    if norm not in ("batch", "scan"):
        raise ValueError(f"norm must be 'batch' or 'scan', got {norm!r}")
    if authors_compat:
        attention_kwargs = {**(attention_kwargs or {}), "authors_compat": True}
        aggregation_kwargs = {**(aggregation_kwargs or {}), "authors_compat": True}
    backbone = MinkFPN(
        in_channels=1,
        out_channels=feature_size,
        planes=tuple(planes),
        layers=tuple(layers),
        conv0_kernel_size=conv0_kernel_size,
        block=block,
        attention=attention,
        attention_kwargs=attention_kwargs,
        attention_residual=attention_residual,
    )
    if norm == "scan":
        from helios_lpr.model.sparse import use_scan_norm

        use_scan_norm(backbone)
    aggregator = build_salad(
        feature_size, num_clusters, cluster_dim, token_dim, **(aggregation_kwargs or {})
    )
    dim = aggregator.output_dim
    return HeliosNet(backbone, aggregator, dim, quantization_step, keep_zero_points=authors_compat)
