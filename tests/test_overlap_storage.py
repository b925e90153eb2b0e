"""Overlap files: our .npz round trip, the benchmark's text matrix (export/import, streamed), bad
shapes."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from helios_lpr.io.benchmark import write_sequence
from helios_lpr.io.sequences import load_location
from helios_lpr.overlap import OverlapMatrix, export_text, load_overlap, save_overlap


@pytest.fixture
def place(tmp_path):
    """Town01-Aeva (3 scans) and Town01-Ouster (2 scans); their scans are never read here."""
    rng = np.random.default_rng(0)
    for name, n in (("Town01-Aeva", 3), ("Town01-Ouster", 2)):
        scans = [rng.uniform(0.0, 0.5, size=(8192, 4)).astype(np.float32) for _ in range(n)]
        write_sequence(tmp_path / name, np.arange(n) + 10, scans, rng.uniform(0, 10, size=(n, 2)))
    return tmp_path, load_location(tmp_path, "Town")


def hand_matrix() -> OverlapMatrix:
    dense = np.array(
        [
            [1.0, 0.61234567, 0.0, 0.25, 0.0],
            [0.61234567, 1.0, 0.5, 0.0, 1e-6],
            [0.0, 0.5, 1.0, 0.0, 0.0],
            [0.25, 0.0, 0.0, 1.0, 0.75],
            [0.0, 0.3, 0.0, 0.75, 1.0],  # deliberately not symmetric (row 4 vs column 4)
        ],
        dtype=np.float32,
    )
    return OverlapMatrix(
        sp.csr_matrix(dense), ["Town01-Aeva", "Town01-Ouster"], [3, 2], "Town", 4.0, 6.0, 200
    )


def test_npz_round_trip_is_exact(tmp_path):
    om = hand_matrix()
    back = load_overlap(save_overlap(tmp_path / "o.npz", om))
    np.testing.assert_array_equal(back.matrix.toarray(), om.matrix.toarray())
    assert (back.names, back.counts, back.place, back.shard) == (
        om.names,
        om.counts,
        "Town",
        (0, 1),
    )
    assert (back.voxel_m, back.tau_m, back.gate_m) == (4.0, 6.0, 200.0)
    with np.load(tmp_path / "o.npz", allow_pickle=False) as f:  # no pickles inside
        assert str(f["format"]) == "helios-overlap-v1"


def test_text_export_writes_the_benchmark_layout(tmp_path):
    path = export_text(hand_matrix(), tmp_path / "overlap_matrix_Town.txt")
    lines = path.read_text().splitlines()
    assert len(lines) == 5 and all(len(line.split()) == 5 for line in lines)
    assert lines[0].split() == ["1", "0.61235", "0", "0.25", "0"]  # 5 significant digits
    assert lines[1].split()[4] == "1e-06"


def test_text_round_trip_keeps_five_digits_and_asymmetry(tmp_path, place):
    _, location = place
    om = hand_matrix()
    back = load_overlap(save_overlap(tmp_path / "m.txt", om), location)
    np.testing.assert_allclose(back.matrix.toarray(), om.matrix.toarray(), rtol=1e-5)
    assert back.matrix.toarray()[4, 1] == np.float32(0.3) and back.matrix.toarray()[1, 4] != 0.3
    assert back.names == location.names and back.matrix.dtype == np.float32
    assert back.matrix.nnz == om.matrix.nnz  # zeros are not stored


def test_text_import_accepts_other_whitespace(tmp_path, place):
    _, location = place
    rows = ["1\t0 0 0 0", "0  1 0 0 0", "0 0 1 0 0", "0 0 0 1 0.5", "0 0 0 0.5 1", ""]
    (tmp_path / "m.txt").write_text("\n".join(rows) + "\n")
    back = load_overlap(tmp_path / "m.txt", location)
    assert back.matrix.toarray()[3, 4] == 0.5 and back.matrix.nnz == 7


@pytest.mark.parametrize(
    "rows, match",
    [
        (["1 0 0 0 0"] * 4, "4 rows, expected 5"),
        (["1 0 0 0 0"] * 6, "more than 5 rows"),
        (["1 0 0 0 0"] * 2 + ["1 0 0 0"] + ["1 0 0 0 0"] * 2, "row 3 has 4 values, expected 5"),
        (["1 0 0 0 0"] + ["1 0 x 0 0"] + ["1 0 0 0 0"] * 3, "row 2 is not"),
    ],
)
def test_text_of_the_wrong_shape_names_file_and_folders(tmp_path, place, rows, match):
    _, location = place
    path = tmp_path / "overlap_matrix_Town.txt"
    path.write_text("\n".join(rows) + "\n")
    with pytest.raises(ValueError, match=match) as info:
        load_overlap(path, location)
    assert str(path) in str(info.value)
    if "row 2 is not" not in match:
        assert "Town01-Aeva" in str(info.value)


def test_text_needs_the_location(tmp_path):
    export_text(hand_matrix(), tmp_path / "m.txt")
    with pytest.raises(ValueError, match="no folder names"):
        load_overlap(tmp_path / "m.txt")


def test_npz_for_other_folders_is_refused(tmp_path, place):
    _, location = place
    om = hand_matrix()
    other = OverlapMatrix(om.matrix, ["Town01-Aeva", "Town01-Avia"], [3, 2], "Town")
    save_overlap(tmp_path / "o.npz", other)
    with pytest.raises(ValueError, match="Town01-Avia:2 vs Town01-Ouster:2"):
        load_overlap(tmp_path / "o.npz", location)


def test_unknown_suffix_and_foreign_npz_are_refused(tmp_path):
    with pytest.raises(ValueError, match=".npz"):
        save_overlap(tmp_path / "o.csv", hand_matrix())
    np.savez(tmp_path / "x.npz", a=np.zeros(3))
    with pytest.raises(ValueError, match="not a helios-overlap-v1"):
        load_overlap(tmp_path / "x.npz")
    with pytest.raises(ValueError, match="not found"):
        load_overlap(tmp_path / "missing.npz")


def test_partial_shard_cannot_be_exported(tmp_path):
    om = hand_matrix()
    om.shard = (0, 2)
    with pytest.raises(ValueError, match="merge the shards"):
        export_text(om, tmp_path / "m.txt")
