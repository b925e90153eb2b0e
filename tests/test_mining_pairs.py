"""Training tuples: overlap classes, distance classes, several places, the file format, and the FOV
case."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from helios_lpr.io import load_location
from helios_lpr.io.benchmark import write_sequence
from helios_lpr.losses.masks import masks_from_overlap
from helios_lpr.overlap import (
    OverlapMatrix,
    PairIndex,
    mine_distance,
    mine_overlap,
    overlap_matrix,
    save_overlap,
)
from helios_lpr.overlap.synthetic import FOVS, cast_scan, make_city, sensor_pose

TOWN = np.array(
    [
        [1.0, 0.9, 0.5, 0.2, 0.0],
        [0.9, 1.0, 0.0, 0.51, 0.0],
        [0.5, 0.0, 1.0, 0.0, 0.0],
        [0.2, 0.51, 0.0, 1.0, 0.0],
        [0.0, 0.0, 0.3, 0.0, 1.0],  # row 4 differs from column 4: rows are queries
    ],
    dtype=np.float32,
)


def write_folder(root, name, xy, rng):
    scans = [rng.uniform(0.0, 0.5, size=(8192, 4)).astype(np.float32) for _ in xy]
    write_sequence(root / name, np.arange(len(xy)) * 100 + 7, scans, np.asarray(xy, dtype=float))


@pytest.fixture
def split(tmp_path):
    """Town: Town01-Aeva (3 scans) + Town01-Ouster (2); Bridge: Bridge01-Avia (2)."""
    rng = np.random.default_rng(0)
    write_folder(tmp_path, "Town01-Aeva", [(0, 0), (5, 0), (30, 0)], rng)
    write_folder(tmp_path, "Town01-Ouster", [(0, 8), (80, 0)], rng)
    write_folder(tmp_path, "Bridge01-Avia", [(0, 0), (3, 0)], rng)
    town = OverlapMatrix(sp.csr_matrix(TOWN), ["Town01-Aeva", "Town01-Ouster"], [3, 2], "Town")
    bridge = OverlapMatrix(
        sp.csr_matrix(np.array([[1, 0.7], [0.7, 1]], np.float32)), ["Bridge01-Avia"], [2], "Bridge"
    )
    save_overlap(tmp_path / "overlap_Town.npz", town)
    save_overlap(tmp_path / "overlap_Bridge.npz", bridge)
    return tmp_path


def test_overlap_classes_per_query(split):
    index = mine_overlap(split)
    # Places sorted: Bridge (rows 0-1), then Town (rows 2-6).
    assert index.names == ["Bridge01-Avia", "Town01-Aeva", "Town01-Ouster"]
    np.testing.assert_array_equal(index.offsets, [0, 2, 5, 7])
    t = 2  # first Town row
    idx, ov = index.positives(t)
    np.testing.assert_array_equal(idx, [t + 1])
    np.testing.assert_array_equal(ov, [np.float32(0.9)])
    idx, ov = index.semi_positives(t)
    np.testing.assert_array_equal(idx, [t + 2, t + 3])  # 0.5 is semi (positive needs > 0.5)
    np.testing.assert_array_equal(ov, np.float32([0.5, 0.2]))
    assert len(index.positives(t + 4)[0]) == 0
    np.testing.assert_array_equal(index.semi_positives(t + 4)[0], [t + 2])
    np.testing.assert_array_equal(index.has_positive, [True, True, True, True, False, True, False])
    assert index.scan_paths[2] == "Town01-Aeva/LiDAR/7.bin"
    assert index.kind == "overlap"


def test_self_is_never_a_positive(split):
    index = mine_overlap(split)
    for i in range(len(index)):
        assert i not in index.positives(i)[0] and i not in index.semi_positives(i)[0]


def test_cross_place_pairs_are_negatives(split):
    index = mine_overlap(split)
    block = index.overlap_block(np.arange(7))
    assert np.all(block[:2, 2:] == 0) and np.all(block[2:, :2] == 0)
    np.testing.assert_array_equal(block[2:, 2:], TOWN)


def test_overlap_block_feeds_the_batch_masks(split):
    index = mine_overlap(split)
    batch = np.array([2, 3, 4, 5, 3])  # a duplicate of scan 3
    block = index.overlap_block(batch)
    assert block.dtype == np.float32 and block.shape == (5, 5)
    assert block[0, 1] == np.float32(0.9) and block[1, 4] == 1.0 and np.all(np.diag(block) == 1)
    masks = masks_from_overlap(block, batch)
    assert masks.positive[0, 1] and masks.semi[0, 2] and masks.semi[0, 3] and masks.negative[2, 1]
    assert not (masks.positive[1, 4] or masks.semi[1, 4] or masks.negative[1, 4])  # same scan


def test_pair_index_file_round_trip(split, tmp_path):
    index = mine_overlap(split)
    back = PairIndex.load(index.save(tmp_path / "tuples.npz"))
    assert back.scan_paths == index.scan_paths and back.names == index.names
    np.testing.assert_array_equal(back.timestamps_ns, index.timestamps_ns)
    np.testing.assert_array_equal(back.positions_m, index.positions_m)
    np.testing.assert_array_equal(
        back.overlap_block(np.arange(7)), index.overlap_block(np.arange(7))
    )
    assert back.kind == "overlap" and back.positive_overlap == 0.5
    with np.load(tmp_path / "tuples.npz", allow_pickle=False) as f:
        assert str(f["format"]) == "helios-pairs-v1" and f["timestamps_ns"].dtype == np.int64


def test_split_of_symlinked_folders_mines_like_the_original(split, tmp_path):
    linked = tmp_path / "linked"
    linked.mkdir()
    for entry in split.iterdir():
        if entry.name != "linked":
            (linked / entry.name).symlink_to(entry)
    original, composed = mine_overlap(split), mine_overlap(linked)
    assert composed.scan_paths == original.scan_paths
    np.testing.assert_array_equal(
        composed.overlap_block(np.arange(7)), original.overlap_block(np.arange(7))
    )


def test_distance_classes_and_their_overlap_encoding(split):
    index = mine_distance(split, d_pos_m=10.0, d_neg_m=50.0)
    t = 2  # Town01-Aeva (0, 0); others (5, 0), (30, 0), Ouster (0, 8), (80, 0)
    np.testing.assert_array_equal(index.positives(t)[0], [t + 1, t + 3])
    np.testing.assert_array_equal(index.positives(t)[1], [1.0, 1.0])
    np.testing.assert_array_equal(index.semi_positives(t)[0], [t + 2])
    np.testing.assert_array_equal(index.semi_positives(t)[1], [0.25])
    block = index.overlap_block([t, t + 1, t + 2, t + 4, 0])
    masks = masks_from_overlap(block, [t, t + 1, t + 2, t + 4, 0])
    assert masks.positive[0, 1] and masks.semi[0, 2] and masks.negative[0, 3]
    assert masks.negative[0, 4]  # Bridge01-Avia (0, 0) is another place: negative, not "0 m away"
    assert index.kind == "distance" and (index.d_pos_m, index.d_neg_m) == (10.0, 50.0)


def test_distance_settings_are_checked(split):
    with pytest.raises(ValueError, match="d_pos"):
        mine_distance(split, d_pos_m=50.0, d_neg_m=10.0)
    with pytest.raises(ValueError, match="band_overlap"):
        mine_distance(split, band_overlap=0.7)


def test_matrix_for_other_folders_names_the_file(split):
    wrong = OverlapMatrix(sp.csr_matrix(TOWN), ["Town01-Aeva", "Town01-Velodyne"], [3, 2], "Town")
    save_overlap(split / "overlap_Town.npz", wrong)
    with pytest.raises(ValueError, match="overlap_Town.npz.*Town01-Velodyne"):
        mine_overlap(split)


def test_missing_matrix_names_the_place(split):
    (split / "overlap_Bridge.npz").unlink()
    with pytest.raises(ValueError, match="Bridge"):
        mine_overlap(split)


def test_negative_entries_are_refused(split):
    bad = TOWN.copy()
    bad[0, 4] = -1.0  # the authors' tool (A) left uncomputed entries at -1
    save_overlap(
        split / "overlap_Town.npz",
        OverlapMatrix(sp.csr_matrix(bad), ["Town01-Aeva", "Town01-Ouster"], [3, 2], "Town"),
    )
    with pytest.raises(ValueError, match="negative overlaps"):
        mine_overlap(split)


def test_text_matrices_are_accepted(split):
    from helios_lpr.overlap import export_text, load_overlap

    town = load_overlap(split / "overlap_Town.npz")
    export_text(town, split / "overlap_Town.txt")
    index = mine_overlap(split, [split / "overlap_Town.txt", split / "overlap_Bridge.npz"])
    np.testing.assert_array_equal(index.overlap_block(np.arange(2, 7)), TOWN)


def test_turned_narrow_scan_is_a_distance_positive_but_not_an_overlap_one(tmp_path):
    """The paper's motivating case: same spot, narrow FOV looking the other way."""
    rng = np.random.default_rng(5)
    city = make_city(rng, 400.0)
    for name, yaw in (("Town01-Avia", 0.0), ("Town02-Avia", np.pi)):
        pose = sensor_pose(150.0, 0.0, yaw)
        scan = cast_scan(city, pose, FOVS["Avia"], rng)
        bench = np.hstack([scan[:, :3] / 100.0, scan[:, 3:]]).astype(np.float32)
        write_sequence(
            tmp_path / name, np.array([1]), [bench], np.array([[150.0, 0.0]]), pose[None]
        )
    om = overlap_matrix(load_location(tmp_path, "Town"), progress=False, workers=1)
    assert om.matrix[0, 1] < 0.05
    save_overlap(tmp_path / "overlap_Town.npz", om)
    by_overlap = mine_overlap(tmp_path)
    by_distance = mine_distance(tmp_path, d_pos_m=10.0, d_neg_m=50.0)
    assert len(by_overlap.positives(0)[0]) == 0
    np.testing.assert_array_equal(by_distance.positives(0)[0], [1])
