"""MinkLoc3Dv2 (Komorowski, 2022) on our pure-PyTorch sparse convolutions (NETWORK.md 12).

The benchmark's model file (``model_minkloc3dv2/models/minkloc3dv2.txt``): MinkFPN with planes (64,
128, 64, 32), layers (1, 1, 1, 1), two top-down levels, a k5 stem and ECABasicBlocks, 256 channels
at stride 4, GeM (p init 3) -> 256-d, not normalised; Cartesian quantisation with step 0.01 (1 m
voxels in /100 units) and a constant feature 1. It is HeLiOS's backbone without window attention, so
it reuses ``MinkFPN(block="eca", attention="none")`` and the HeLiOS network wrapper.

Training (``helios train --model minkloc3dv2``): TSAP with tau 0.01 and 4 positives (``loss.kind:
tsap``), Adam lr 1e-3, weight decay 1e-4; the benchmark used batches of 2048, 400 epochs, milestones
250/350, and the block-removal augmentation scale U(0.02, 0.33).
"""

from __future__ import annotations

from helios_lpr.model.helios_net import HeliosNet
from helios_lpr.model.quantize import QUANTIZATION_STEP


def build_minkloc3dv2(
    feature_size: int = 256,
    planes: tuple[int, ...] = (64, 128, 64, 32),
    layers: tuple[int, ...] = (1, 1, 1, 1),
    num_top_down: int = 2,
    conv0_kernel_size: int = 5,
    gem_p: float = 3.0,
    quantization_step: float = QUANTIZATION_STEP,
) -> HeliosNet:
    """``model(points: list[(N_i, 3|4)] /100 units) -> (B, feature_size)``."""
    from helios_lpr.model.aggregation import GeM
    from helios_lpr.model.backbone import MinkFPN

    backbone = MinkFPN(
        in_channels=1,
        out_channels=feature_size,
        planes=tuple(planes),
        layers=tuple(layers),
        num_top_down=num_top_down,
        conv0_kernel_size=conv0_kernel_size,
        block="eca",
        attention="none",
    )
    pooling = GeM(p_init=gem_p, channels=feature_size)
    return HeliosNet(backbone, pooling, feature_size, quantization_step)
