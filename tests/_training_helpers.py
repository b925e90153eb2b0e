"""Small stand-ins for the training tests: a PointNet-ish model and an in-memory pair dataset."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn


@pytest.fixture(autouse=True)
def one_thread():
    """Tiny tensors on a shared 2-core box: thread hand-offs cost more than the maths."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


class TinyPointNet(nn.Module):
    """Per-point MLP with BatchNorm, max pool, dropout, linear: (B,) list -> (B, D)."""

    def __init__(self, dim: int = 8, hidden: int = 16, dropout: float = 0.0, bn: bool = True):
        super().__init__()
        self.descriptor_dim = dim
        self.point_mlp = nn.Sequential(
            nn.Linear(3, hidden), nn.BatchNorm1d(hidden) if bn else nn.Identity(), nn.ReLU(),
            nn.Linear(hidden, 2 * hidden),
        )
        self.head = nn.Sequential(nn.Dropout(dropout), nn.Linear(2 * hidden, dim))

    def forward(self, points: list[torch.Tensor]) -> torch.Tensor:
        sizes = [len(p) for p in points]
        feats = self.point_mlp(torch.cat(points) * 10.0)  # (sum N, 2h)
        pooled = torch.stack([f.max(dim=0).values for f in torch.split(feats, sizes)])  # (B, 2h)
        return self.head(pooled)


class ToyPairs:
    """N scans on a 1-D track (metres); ov(i, j) = max(0, 1 - |x_i - x_j| / reach): a PairIndex
    stand-in."""

    def __init__(self, n: int = 40, reach: float = 25.0, seed: int = 0) -> None:
        rng = np.random.default_rng(seed)
        self.x = np.sort(rng.uniform(0, 5.0 * n, n))
        d = np.abs(self.x[:, None] - self.x[None])
        self.overlap = np.clip(1.0 - d / reach, 0.0, 1.0).astype(np.float32)  # (N, N)
        off = ~np.eye(n, dtype=bool)
        self.has_positive = ((self.overlap > 0.5) & off).any(axis=1)

    def positives(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        idx = np.flatnonzero(self.overlap[i] > 0.5)
        idx = idx[idx != i]
        return idx, self.overlap[i, idx]

    def overlap_block(self, indices) -> np.ndarray:
        idx = np.asarray(indices)
        return self.overlap[np.ix_(idx, idx)].copy()


class ToyScans:
    """Scan i: landmarks of the world seen from x_i, with a per-scan point count; /100 units."""

    def __init__(self, pairs: ToyPairs, seed: int = 0) -> None:
        rng = np.random.default_rng(seed)
        self.landmarks = rng.uniform([-50, -50, 0], [pairs.x.max() + 50, 50, 20], (600, 3))
        self.x = pairs.x
        self.seed = seed

    def load_many(self, indices) -> list[np.ndarray]:
        out = []
        for i in indices:
            rng = np.random.default_rng([self.seed, int(i)])
            local = self.landmarks - np.array([self.x[int(i)], 0.0, 0.0])
            near = local[np.linalg.norm(local[:, :2], axis=1) < 60.0]
            n = int(rng.integers(20, 40))
            pick = near[rng.integers(len(near), size=n)] + rng.normal(0, 0.5, (n, 3))
            out.append((pick / 100.0).astype(np.float32))
        return out


def toy_validator(pairs: ToyPairs, scans: ToyScans):
    """Recall@1 of nearest-descriptor retrieval over all toy scans (true: ov > 0.5)."""
    clouds = scans.load_many(range(len(pairs.x)))

    def validate(model: nn.Module) -> dict[str, float]:
        was = model.training
        model.eval()
        with torch.no_grad():
            desc = model([torch.from_numpy(c) for c in clouds])
        model.train(was)
        d = torch.cdist(desc, desc).fill_diagonal_(float("inf"))
        top1 = d.argmin(dim=1).numpy()
        hits = pairs.overlap[np.arange(len(top1)), top1] > 0.5
        return {"val_ar1": float(hits[pairs.has_positive].mean())}

    return validate


TOY_OVERRIDES = [
    "train.batch_size=8",
    "train.chunk_size=3",
    "train.epochs=3",
    "train.milestones=[2]",
    "train.checkpoint_every_steps=3",
    "loss.tsap_tau=0.1",
    "model.name=tiny-test",
]


def toy_run(run: str, mode: str, every: int, kill_at: int = -1) -> None:
    """A toy training run in `run`; mode "kill" SIGKILLs itself before step kill_at + 1, "resume"
    continues from run/last.safetensors."""
    import os
    import signal

    from helios_lpr.config import HeliosConfig, apply_overrides
    from helios_lpr.training.loop import TrainData, Trainer

    cfg = apply_overrides(HeliosConfig(), [*TOY_OVERRIDES, f"train.checkpoint_every_steps={every}"])
    pairs = ToyPairs(40)
    scans = ToyScans(pairs)
    torch.manual_seed(0)

    class Killed(Trainer):
        def train_step(self, batch: list[int]) -> dict[str, float]:
            if mode == "kill" and self.state.global_step == kill_at:
                os.kill(os.getpid(), signal.SIGKILL)
            return super().train_step(batch)

    trainer = Killed(TinyPointNet(), cfg, TrainData(pairs, scans), run,
                     toy_validator(pairs, scans), progress=False, device=torch.device("cpu"))
    if mode == "resume":
        trainer.resume()
    trainer.fit()


DDP_OVERRIDES = ["train.batch_size=8", "train.chunk_size=1", "train.epochs=2", "train.augment=true"]


def ddp_trainer(run: str):
    """Toy trainer for the DDP comparison: chunks of one scan, so BN statistics do not depend on
    how the global batch is split between ranks."""
    from helios_lpr.config import HeliosConfig, apply_overrides
    from helios_lpr.training.loop import TrainData, Trainer

    cfg = apply_overrides(HeliosConfig(), [*TOY_OVERRIDES, *DDP_OVERRIDES])
    pairs = ToyPairs(40)
    torch.manual_seed(0)
    return Trainer(TinyPointNet(), cfg, TrainData(pairs, ToyScans(pairs)), run, None,
                   progress=False, device=torch.device("cpu"))


def ddp_worker(rank: int, world: int, port: int, out_dir: str) -> None:
    """torch.multiprocessing.spawn target: one gloo rank of a toy run; writes its losses."""
    import json
    import os

    import torch.distributed as dist

    torch.set_num_threads(1)
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), LOCAL_RANK=str(rank))
    dist.init_process_group("gloo", rank=rank, world_size=world)
    try:
        trainer = ddp_trainer(os.path.join(out_dir, "run"))
        trainer.fit()
        losses = [row["loss"] for row in trainer.state.step_rows]
        weights = {k: v.tolist() for k, v in trainer.model.module.state_dict().items()}
        with open(os.path.join(out_dir, f"rank{rank}.json"), "w") as handle:
            json.dump({"losses": losses, "weights": weights}, handle)
    finally:
        dist.destroy_process_group()


def write_place(split, place: str, sessions: int, sensors: tuple[str, ...], rng,
                world_points: int = 2000, session_shift_m: float = 0.7,
                frame_ns: int = 10**9) -> None:
    """Benchmark folders `split/<place><NN>-<sensor>`: scans of a landmark world along x (5 m
    apart, session s shifted by s x session_shift_m, one scan per frame_ns), in the sensor frame,
    8192 points each."""
    from helios_lpr.io import write_sequence

    world = rng.uniform([-20, -30, 0], [80, 30, 10], (world_points, 3))  # (P, 3) metres
    for s in range(1, sessions + 1):
        for sensor in sensors:
            xs = np.arange(0.0, 60.0, 5.0) + session_shift_m * s
            scans, poses = [], []
            for x in xs:
                local = world - np.array([x, 0.0, 0.0])
                near = local[np.linalg.norm(local[:, :2], axis=1) < 40.0]
                if sensor == "Aeva":  # a narrow forward field of view
                    near = near[near[:, 0] > np.abs(near[:, 1])]
                pick = near[rng.integers(len(near), size=8192)]
                scans.append(np.c_[pick / 100.0, np.full(8192, 0.5)].astype(np.float32))
                pose = np.eye(4)
                pose[0, 3] = x
                poses.append(pose)
            stamps = 1_700_000_000_000_000_000 + np.arange(len(xs), dtype=np.int64) * frame_ns
            write_sequence(split / f"{place}{s:02d}-{sensor}", stamps, scans,
                           np.c_[xs, np.zeros_like(xs)], np.stack(poses))
