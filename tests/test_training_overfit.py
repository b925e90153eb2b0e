"""Does HeLiOS-S fit the place it trains on? (issue 31's overfit test, slow suite)

A small fixed training set: the demo preset's Campus, sessions 1 and 2 (4 sensors each, about 300
scans). HeLiOS-S trains on it for a fixed step budget and is evaluated on the same scans under the
benchmark protocol (Table I cells, overlap > 0.5): it must end well above its own initial weights
and above Scan Context there. The training scans are not augmented: this tests that network, loss
and optimiser can fit. With the default (MinkLoc3Dv2) augmentation the same 60 steps reach 0.428
against Scan Context's 0.593, and the test fails (docs/RESULTS.md 9.3).
"""

from __future__ import annotations

import pytest

STEPS = 90  # 60 steps took 11 min on one thread of a loaded 2-core EPYC (0.620 against 0.593)
MARGIN_OVER_INITIAL = 0.10


def _fit(tmp_path, overrides: list[str]) -> dict[str, float]:
    import torch

    from helios_lpr.config import HeliosConfig, apply_overrides
    from helios_lpr.demo import describe_and_evaluate
    from helios_lpr.evaluation.descriptors import handcrafted_describer, method_retriever
    from helios_lpr.handcrafted import METHODS
    from helios_lpr.simulation import simulate
    from helios_lpr.training.bn_stats import untrained_reference
    from helios_lpr.training.checkpoint import load_model
    from helios_lpr.training.loop import train
    from helios_lpr.training.validation import SplitValidator, mean_ar1

    data = tmp_path / "data"
    simulate("demo", data, seed=0, progress=False, places=["Campus"], sessions=[1, 2])
    config = apply_overrides(HeliosConfig(), [
        "model.name=helios-s", "train.batch_size=32", "train.chunk_size=32", "train.epochs=100",
        f"train.max_steps={STEPS}", "train.milestones=[1000]", "train.device=cpu",
        "train.seed=0", *overrides,
    ])
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        train(config, data, tmp_path / "run", progress=False, validate=False)
        place = SplitValidator(data / "train", config, torch.device("cpu"), ["Campus"],
                               key="ar1")
        trained = place(load_model(tmp_path / "run" / "last.safetensors"))["ar1"]
        initial = place(untrained_reference(config, data / "train", 0))["ar1"]
    finally:
        torch.set_num_threads(threads)
    method = METHODS["scancontext"]
    sc = describe_and_evaluate("scancontext", handcrafted_describer(method),
                               method_retriever(method), data, tmp_path / "sc", False, "train")
    return {"trained": trained, "initial": initial, "scancontext": mean_ar1(sc)}


@pytest.mark.slow
@pytest.mark.timeout(1500)
def test_helios_s_fits_its_training_place_above_its_initial_weights_and_scan_context(tmp_path):
    ar1 = _fit(tmp_path, ["train.augment=false", "train.bn_recalibrate_scans=256"])
    assert ar1["trained"] > ar1["initial"] + MARGIN_OVER_INITIAL, ar1
    assert ar1["trained"] > ar1["scancontext"], ar1
