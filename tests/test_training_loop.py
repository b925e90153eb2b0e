"""Training loop: run folder, metrics, schedule, best/last, load_model, time budget, resume."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from _training_helpers import (
    TOY_OVERRIDES,
    TinyPointNet,
    ToyPairs,
    ToyScans,
    one_thread,  # noqa: F401  (autouse fixture)
    toy_run,
    toy_validator,
)
from helios_lpr.config import HeliosConfig, apply_overrides, load_config
from helios_lpr.model import registry
from helios_lpr.training.checkpoint import load_model, read_checkpoint, save_checkpoint
from helios_lpr.training.loop import TrainData, Trainer
from helios_lpr.training.sampler import PairBatchSampler

TESTS = Path(__file__).resolve().parent


def make_trainer(run: Path, overrides: list[str] = (), validate: bool = True) -> Trainer:
    cfg = apply_overrides(HeliosConfig(), [*TOY_OVERRIDES, *overrides])
    pairs = ToyPairs(40)
    scans = ToyScans(pairs)
    torch.manual_seed(0)
    model = TinyPointNet()
    val = toy_validator(pairs, scans) if validate else None
    return Trainer(model, cfg, TrainData(pairs, scans), run, val, progress=False,
                   device=torch.device("cpu"))


def read_csv(path: Path) -> list[dict[str, str]]:
    with path.open() as handle:
        return list(csv.DictReader(handle))


def test_fit_writes_the_run_folder_and_follows_the_schedule(tmp_path, monkeypatch):
    run = tmp_path / "run"
    trainer = make_trainer(run)
    rows = trainer.fit()
    assert {p.name for p in run.iterdir()} == {
        "config.yaml", "last.safetensors", "best.safetensors", "metrics.csv", "steps.csv",
        "curves.png",
    }
    metrics = read_csv(run / "metrics.csv")
    assert [int(r["epoch"]) for r in metrics] == [1, 2, 3] == [r["epoch"] for r in rows]
    for key in ("loss", "tsap", "ps_guided", "sn_guided", "val_ar1", "lr", "steps"):
        assert key in metrics[0]
    # MultiStepLR([2]): epochs 1-2 at 1e-3, epoch 3 at 1e-4 (the lr column is the epoch's lr).
    assert [float(r["lr"]) for r in metrics] == pytest.approx([1e-3, 1e-3, 1e-4])
    steps = read_csv(run / "steps.csv")
    assert len(steps) == sum(int(r["steps"]) for r in metrics) == trainer.state.global_step
    assert load_config(run / "config.yaml") == trainer.config
    # best.safetensors holds the epoch with the highest validation AR@1.
    _, _, best_state = read_checkpoint(run / "best.safetensors")
    best = max(metrics, key=lambda r: float(r["val_ar1"]))
    assert best_state["val_ar1"] == pytest.approx(float(best["val_ar1"]))
    # load_model rebuilds the model from the embedded config.
    monkeypatch.setitem(registry.MODELS, "tiny-test", lambda **kw: TinyPointNet(**kw))
    model = load_model(run / "last.safetensors")
    for key, value in trainer.model.state_dict().items():
        assert torch.equal(model.state_dict()[key], value)
    assert not model.training
    assert not list(run.glob(".*tmp*"))  # atomic writes leave no temporaries


def test_training_reduces_the_loss(tmp_path):
    # Without augmentation the toy task is learnt in a few dozen steps (AR@1 about 0.2 -> 0.75).
    trainer = make_trainer(tmp_path / "run", ["train.epochs=30", "train.milestones=[100]",
                                              "train.lr=3e-3", "train.batch_size=16",
                                              "train.chunk_size=8", "train.augment=false"])
    rows = trainer.fit()
    assert rows[-1]["loss"] < 0.7 * rows[0]["loss"]
    assert rows[-1]["val_ar1"] > rows[0]["val_ar1"] + 0.3


def test_val_before_logs_the_untrained_network_as_epoch_0_but_never_as_best(tmp_path):
    run = tmp_path / "run"
    trainer = make_trainer(run, ["train.val_before=true", "train.epochs=1"])
    rows = trainer.fit()
    assert [r["epoch"] for r in rows] == [0, 1] and rows[0]["steps"] == 0
    assert 0.0 <= rows[0]["val_ar1"] <= 1.0
    assert [int(r["epoch"]) for r in read_csv(run / "metrics.csv")] == [0, 1]
    assert trainer.state.best_epoch == 1


def test_steps_per_epoch_cuts_every_epoch_and_steps_the_lr_at_its_end(tmp_path):
    run = tmp_path / "run"
    trainer = make_trainer(run, ["train.epochs=3", "train.steps_per_epoch=2"], validate=False)
    rows = trainer.fit()
    assert [r["steps"] for r in rows] == [2, 2, 2] and trainer.state.global_step == 6
    assert [float(r["lr"]) for r in read_csv(run / "metrics.csv")] == pytest.approx(
        [1e-3, 1e-3, 1e-4]
    )


def test_time_budget_stops_mid_epoch_and_resume_finishes(tmp_path):
    run = tmp_path / "run"
    trainer = make_trainer(run, validate=False)
    rows = trainer.fit(max_minutes=0.0)  # stops after the first step
    assert trainer.state.global_step == 1 and rows[-1]["complete"] is False
    resumed = make_trainer(run, validate=False)
    resumed.resume()
    rows = resumed.fit()
    assert [r["epoch"] for r in rows] == [1, 2, 3] and all(r["complete"] for r in rows)


def test_step_budget_stops_mid_epoch_and_holds_across_resume(tmp_path):
    run = tmp_path / "run"
    trainer = make_trainer(run, ["train.epochs=3", "train.steps_per_epoch=2",
                                 "train.max_steps=3"], validate=False)
    rows = trainer.fit()
    assert trainer.state.global_step == 3 and [r["steps"] for r in rows] == [2, 1]
    assert rows[-1]["complete"] is False
    resumed = make_trainer(run, ["train.epochs=3", "train.steps_per_epoch=2",
                                 "train.max_steps=3"], validate=False)
    resumed.resume()
    resumed.fit()  # the budget is spent: no further step
    assert resumed.state.global_step == 3


def test_load_model_rejects_foreign_files(tmp_path):
    bad = tmp_path / "x.safetensors"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="x.safetensors"):
        load_model(bad)
    with pytest.raises(ValueError, match="does not exist"):
        load_model(tmp_path / "missing.safetensors")
    save_checkpoint(tmp_path / "w.safetensors", TinyPointNet(), HeliosConfig())
    with pytest.raises(ValueError, match="no optimizer"):
        from helios_lpr.training.checkpoint import restore_training

        model = TinyPointNet()
        opt = torch.optim.Adam(model.parameters())
        restore_training(tmp_path / "w.safetensors", model, opt,
                         torch.optim.lr_scheduler.MultiStepLR(opt, [1]))


RESUME_SCRIPT = """
import sys
sys.path.insert(0, {tests!r})
import torch
torch.set_num_threads(1)
from _training_helpers import toy_run
toy_run(sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]))
"""


def test_sigkill_mid_epoch_then_resume_equals_an_uninterrupted_run(tmp_path):
    script = tmp_path / "run_toy.py"
    script.write_text(RESUME_SCRIPT.replace("{tests!r}", repr(str(TESTS))))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    # Checkpoint at step L0 + 2 (inside epoch 2), killed two steps later: work after it is lost.
    sampler = PairBatchSampler(ToyPairs(40), 8, seed=0)
    first, second = len(sampler.batches(0)), len(sampler.batches(1))
    assert second >= 5
    every, kill_at = first + 2, first + 4

    def run(folder: Path, mode: str) -> subprocess.CompletedProcess:
        args = [sys.executable, str(script), str(folder), mode, str(every), str(kill_at)]
        return subprocess.run(args, env=env, capture_output=True, text=True, timeout=240)

    full, broken = tmp_path / "full", tmp_path / "broken"
    toy_run(str(full), "full", every)  # in this process (one thread, like the subprocesses)
    killed = run(broken, "kill")
    assert killed.returncode == -9, killed.stderr
    _, _, state = read_checkpoint(broken / "last.safetensors")
    assert state["loop"]["global_step"] == every and state["sampler"] == {
        "seed": 0, "epoch": 1, "position": 2
    }  # mid-epoch
    resumed = run(broken, "resume")
    assert resumed.returncode == 0, resumed.stderr
    a, _, _ = read_checkpoint(full / "last.safetensors")
    b, _, _ = read_checkpoint(broken / "last.safetensors")
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key
    drop = lambda rows: [{k: v for k, v in r.items() if k != "seconds"} for r in rows]  # noqa: E731
    assert drop(read_csv(full / "metrics.csv")) == drop(read_csv(broken / "metrics.csv"))
    assert read_csv(full / "steps.csv") == read_csv(broken / "steps.csv")


def test_training_curves_png_is_drawn_from_the_run_logs(tmp_path):
    from helios_lpr.training.plot import plot_training_curves

    steps = "step,epoch,loss,tsap\n1,1,0.5,0.6\n2,1,0.4,0.5\n3,2,0.3,0.4\n"
    (tmp_path / "steps.csv").write_text(steps)
    (tmp_path / "metrics.csv").write_text("epoch,steps,val_ar1\n1,2,0.31\n2,1,0.42\n")
    out = plot_training_curves({"run": tmp_path}, tmp_path / "c.png", {"untrained": 0.3})
    assert out.stat().st_size > 5000 and out.read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(ValueError, match="not a training run"):
        plot_training_curves(tmp_path / "missing", tmp_path / "d.png")


def test_attention_lr_scale_gives_the_window_attention_its_own_learning_rate():
    from helios_lpr.model import build_model
    from helios_lpr.model.attention import LocalSphericalAttention
    from helios_lpr.training.loop import build_optimizer

    torch.manual_seed(0)
    model = build_model("helios-s")
    attention = {
        id(p)
        for m in model.modules()
        if isinstance(m, LocalSphericalAttention)
        for p in m.parameters()
    }
    plain, _ = build_optimizer(model, HeliosConfig())
    assert [g["lr"] for g in plain.param_groups] == [1e-3]
    cfg = apply_overrides(HeliosConfig(), ["train.attention_lr_scale=0.1", "train.milestones=[1]"])
    scaled, scheduler = build_optimizer(model, cfg)
    rest, mixed = scaled.param_groups
    assert rest["lr"] == 1e-3 and mixed["lr"] == pytest.approx(1e-4)
    assert {id(p) for p in mixed["params"]} == attention and attention
    assert len(rest["params"]) + len(mixed["params"]) == len(list(model.parameters()))
    scaled.step()  # no gradients: changes nothing, but keeps torch's step order (no warning)
    scheduler.step()  # the LR steps scale both groups
    assert rest["lr"] == pytest.approx(1e-4) and mixed["lr"] == pytest.approx(1e-5)


def test_assignment_lr_scale_gives_only_salads_score_head_and_dustbin_their_own_learning_rate():
    from helios_lpr.model import build_model
    from helios_lpr.model.aggregation import SALAD
    from helios_lpr.model.attention import LocalSphericalAttention
    from helios_lpr.training.loop import build_optimizer

    torch.manual_seed(0)
    model = build_model("helios-s")
    salad = next(m for m in model.modules() if isinstance(m, SALAD))
    assignment = {id(p) for p in [*salad.score.parameters(), salad.dustbin]}
    attention = {
        id(p)
        for m in model.modules()
        if isinstance(m, LocalSphericalAttention)
        for p in m.parameters()
    }
    cfg = apply_overrides(
        HeliosConfig(), ["train.attention_lr_scale=0.1", "train.assignment_lr_scale=0.01"]
    )
    rest, mixed, scored = build_optimizer(model, cfg)[0].param_groups
    assert {id(p) for p in scored["params"]} == assignment
    assert {id(p) for p in mixed["params"]} == attention
    # SALAD's feature head is not part of the assignment: it learns at the full rate
    assert {id(p) for p in salad.cluster_features.parameters()} <= {id(p) for p in rest["params"]}
    assert (rest["lr"], mixed["lr"], scored["lr"]) == pytest.approx((1e-3, 1e-4, 1e-5))
    assert sum(len(g["params"]) for g in (rest, mixed, scored)) == len(list(model.parameters()))
    alone = apply_overrides(HeliosConfig(), ["train.assignment_lr_scale=0.5"])
    assert [g["lr"] for g in build_optimizer(model, alone)[0].param_groups] == pytest.approx(
        [1e-3, 5e-4]
    )


def test_bn_recalibration_gives_checkpoints_the_statistics_of_their_weights_not_another_training(
        tmp_path):
    from helios_lpr.training.bn_stats import estimate_bn_statistics

    plain = make_trainer(tmp_path / "plain", ["train.epochs=2"], validate=False)
    plain.fit()
    recal = make_trainer(tmp_path / "recal", ["train.epochs=2", "train.bn_recalibrate_scans=24",
                                              "train.log_ema_metrics=true"])
    rows = recal.fit()
    # Training is the same step for step: only BN buffers change, and batch statistics train.
    assert read_csv(tmp_path / "plain" / "steps.csv") == read_csv(tmp_path / "recal" / "steps.csv")
    for key, value in plain.model.state_dict().items():
        if "running" not in key and "num_batches" not in key:
            assert torch.equal(recal.model.state_dict()[key], value), key
    # The saved statistics are those of the final weights over the fixed scans.
    bn = "point_mlp.1.running_mean"
    assert not torch.allclose(plain.model.state_dict()[bn], recal.model.state_dict()[bn])
    again = make_trainer(tmp_path / "again", ["train.epochs=2"], validate=False)
    again.model.load_state_dict(recal.model.state_dict())
    estimate_bn_statistics(again.model, recal._bn_scans, 3)  # batches of the chunk size
    assert torch.allclose(again.model.state_dict()[bn], recal.model.state_dict()[bn])
    assert "val_ar1_ema" in rows[-1] and "val_ar1" in rows[-1]
