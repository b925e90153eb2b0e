"""Pair sampler and augmentations."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from _training_helpers import (
    ToyPairs,
    one_thread,  # noqa: F401  (autouse fixture)
)
from helios_lpr.training.augmentation import (
    AugmentConfig,
    augment_batch,
    augment_scan,
    batch_transform,
    jitter,
    remove_block,
)
from helios_lpr.training.sampler import PairBatchSampler


def test_every_batch_element_has_a_positive_in_its_batch():
    pairs = ToyPairs(60)
    sampler = PairBatchSampler(pairs, batch_size=10, seed=3)
    batches = list(sampler)
    assert len(batches) >= 5
    for batch in batches:
        assert len(batch) <= 10 and len(set(batch)) == len(batch)
        for i in batch:
            assert any(pairs.overlap[i, j] > 0.5 for j in batch if j != i)


def test_max_batches_cuts_each_epoch_to_its_first_batches():
    pairs = ToyPairs(60)
    full = PairBatchSampler(pairs, batch_size=8, seed=0)
    short = PairBatchSampler(pairs, batch_size=8, seed=0, max_batches=2)
    assert len(full) > 2 and len(short) == 2
    assert list(short) == full.batches(0)[:2] and short.epoch_done
    short.advance_epoch()
    assert short.batches(1) == full.batches(1)[:2] != full.batches(0)[:2]
    with pytest.raises(ValueError, match="max_batches"):
        PairBatchSampler(pairs, batch_size=8, max_batches=0)


def test_each_anchor_is_drawn_about_once_per_epoch():
    pairs = ToyPairs(60)
    batches = PairBatchSampler(pairs, batch_size=8, seed=0).batches(0)
    seen = {i for b in batches for i in b}
    assert len(seen) >= 0.9 * pairs.has_positive.sum()
    assert not any(not pairs.has_positive[i] for i in seen)


def test_sampler_is_deterministic_in_seed_and_epoch():
    pairs = ToyPairs(60)
    a = PairBatchSampler(pairs, 8, seed=1)
    assert a.batches(0) == PairBatchSampler(pairs, 8, seed=1).batches(0)
    assert a.batches(0) != PairBatchSampler(pairs, 8, seed=2).batches(0)
    assert a.batches(0) != a.batches(1)


def test_sampler_state_resumes_mid_epoch():
    pairs = ToyPairs(60)
    a = PairBatchSampler(pairs, 8, seed=1)
    a.advance_epoch()
    it = iter(a)
    first = [next(it), next(it)]
    state = a.state_dict()
    b = PairBatchSampler(pairs, 8, seed=1)
    b.load_state_dict(state)
    assert first + list(b) == a.batches(1)
    assert b.epoch_done and b.epoch == 1
    with pytest.raises(ValueError, match="seed"):
        PairBatchSampler(pairs, 8, seed=5).load_state_dict(state)


def test_sampler_needs_positives():
    pairs = ToyPairs(10, reach=0.001)
    with pytest.raises(ValueError, match="no scan has a positive"):
        PairBatchSampler(pairs, 8)


def ring_scan(n: int = 4000, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    angle = rng.uniform(0, 2 * np.pi, n)
    radius = rng.uniform(0.05, 0.5, n)  # no point within 5 m of the sensor
    return np.stack([radius * np.cos(angle), radius * np.sin(angle), rng.uniform(-0.02, 0.05, n)],
                    axis=1).astype(np.float32)


def test_augmentation_removes_points_instead_of_zeroing():
    xyz = ring_scan()
    cfg = AugmentConfig(block_probability=1.0)
    for seed in range(10):
        out = augment_scan(xyz, np.random.default_rng(seed), cfg)
        assert 0.5 * len(xyz) < len(out) <= len(xyz)
        # Translation is ~1 m; no point may land near the origin (a zeroed point would).
        assert np.linalg.norm(out[:, :2], axis=1).min() > 0.0
        assert not (np.abs(out).sum(axis=1) < 1e-6).any()
    assert any(
        len(augment_scan(xyz, np.random.default_rng(s), cfg)) < 0.97 * len(xyz) for s in range(10)
    )


def test_scan_yaw_turns_each_scan_on_its_own_and_is_off_by_default():
    xyz = ring_scan()
    off = AugmentConfig(jitter_sigma=0.0, max_remove_fraction=0.0, translate_sigma=0.0,
                        block_probability=0.0)
    # Off (and the other per-scan changes zeroed here): the scan comes back unturned.
    assert np.array_equal(augment_scan(xyz, np.random.default_rng(3), off), xyz)
    on = dataclasses.replace(off, scan_yaw_deg=180.0)
    rng = np.random.default_rng(3)
    turned = [augment_scan(xyz, rng, on) for _ in range(2)]
    for out in turned:  # a rotation about the sensor: ranges and heights kept
        np.testing.assert_allclose(np.linalg.norm(out[:, :2], axis=1),
                                   np.linalg.norm(xyz[:, :2], axis=1), rtol=1e-5)
        np.testing.assert_array_equal(out[:, 2], xyz[:, 2])
    angles = [np.arctan2(o[0, 1], o[0, 0]) - np.arctan2(xyz[0, 1], xyz[0, 0]) for o in turned]
    assert abs(np.sin(angles[0] - angles[1])) > 1e-3  # two scans, two headings
    assert not np.allclose(turned[0], xyz, atol=1e-3)


def test_block_removal_cuts_one_rectangle_of_the_configured_size():
    rng = np.random.default_rng(0)
    xyz = rng.uniform(-1, 1, (20000, 3)).astype(np.float32)
    cfg = AugmentConfig(block_probability=1.0, block_scale=(0.05, 0.05))
    out = remove_block(xyz, np.random.default_rng(1), cfg)
    removed = xyz[~np.isin(xyz[:, 0], out[:, 0])]
    fraction = len(removed) / len(xyz)
    assert 0.035 < fraction < 0.065
    box = (removed[:, :2].max(0) - removed[:, :2].min(0)).prod()
    assert box <= 0.05 * 4 * 1.05  # one rectangle of 5 % of the 2 x 2 bounding box


def test_jitter_is_clipped_and_augmentation_deterministic():
    xyz = ring_scan()
    cfg = AugmentConfig()
    delta = jitter(xyz, np.random.default_rng(0), cfg) - xyz
    assert np.abs(delta).max() <= cfg.jitter_clip + 1e-7
    a = augment_batch([xyz, xyz], np.random.default_rng(5))
    b = augment_batch([xyz, xyz], np.random.default_rng(5))
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert a[0].dtype == np.float32


def test_batch_transform_is_a_small_rotation_with_optional_flip():
    flips = 0
    for seed in range(200):
        m = batch_transform(np.random.default_rng(seed), AugmentConfig())
        np.testing.assert_allclose(m @ m.T, np.eye(3), atol=1e-12)
        assert m[2, 2] == 1.0
        flips += np.linalg.det(m) < 0
        angle = np.degrees(np.arccos(np.clip(abs(m[0, 0]), -1, 1)))
        assert angle <= 5.0 + 1e-9
    assert 60 < flips < 140  # p(flip x) + p(no x) p(flip y) = 0.25 + 0.75 * 0.25 = 0.4375
