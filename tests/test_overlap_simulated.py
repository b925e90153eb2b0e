"""End to end on the simulator's output (preset tiny): the overlap matrix, then mining."""

from __future__ import annotations

import numpy as np
import pytest

from helios_lpr.io import load_location, load_scan
from helios_lpr.overlap import mine_distance, mine_overlap, overlap, overlap_matrix, save_overlap
from helios_lpr.overlap.matrix import world_poses
from helios_lpr.types import NARROW_SENSORS, FolderName

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from helios_lpr.simulation import simulate

    return simulate("tiny", tmp_path_factory.mktemp("tiny"), seed=0, progress=False) / "train"


def test_simulated_matrix_equals_the_pairwise_function(tiny):
    location = load_location(tiny, "Campus")
    om = overlap_matrix(location, workers=2, progress=False)
    poses = world_poses(location)
    paths = [p for s in location.sequences for p in s.scan_paths]
    clouds = [
        load_scan(p, "benchmark")[:, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
        for p, T in zip(paths, poses, strict=True)
    ]
    dense = om.matrix.toarray()
    for i in range(len(clouds)):
        for j in range(i + 1, len(clouds)):
            assert dense[i, j] == dense[j, i] == np.float32(overlap(clouds[i], clouds[j])), (i, j)
    assert np.all(np.diag(dense) == 1)


def test_simulated_split_mines_fewer_narrow_positives_than_distance(tiny):
    for place in ("Campus",):
        save_overlap(
            tiny / f"overlap_{place}.npz",
            overlap_matrix(load_location(tiny, place), progress=False),
        )
    by_overlap = mine_overlap(tiny)
    by_distance = mine_distance(tiny, d_pos_m=10.0, d_neg_m=50.0)
    assert by_overlap.names == by_distance.names
    assert by_overlap.has_positive.mean() > 0.5
    # Narrow-FOV queries: distance mining calls scans behind them positives; overlap does not.
    narrow = [
        i
        for s, name in enumerate(by_overlap.names)
        if FolderName.parse(name).sensor in NARROW_SENSORS
        for i in range(by_overlap.offsets[s], by_overlap.offsets[s + 1])
    ]
    wrong = 0
    for i in narrow:
        d_pos = set(by_distance.positives(i)[0].tolist())
        o_pos = set(by_overlap.positives(i)[0].tolist())
        wrong += len(d_pos - o_pos)
    assert wrong > 0
