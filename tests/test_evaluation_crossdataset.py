"""Long-term / unseen-sensor evaluation: queries of another root vs a HeLiPR-layout database."""

from __future__ import annotations

import numpy as np
import pytest

from helios_lpr.evaluation.crossdataset import (
    combine_locations,
    cross_overlap,
    evaluate_cross_dataset,
)
from helios_lpr.io import load_location, load_scan
from helios_lpr.overlap import overlap
from helios_lpr.overlap.synthetic import make_city, write_synthetic_place


@pytest.fixture(scope="module")
def two_roots(tmp_path_factory):
    """Same streets; database = Ouster in one root, queries = Velodyne ('unseen') in another."""
    rng = np.random.default_rng(3)
    base = tmp_path_factory.mktemp("cross")
    city = make_city(rng, 400.0, pitch_m=60.0)
    kw = dict(spacing_m=8.0, leg_m=60.0, pitch_m=30.0, city=city)
    write_synthetic_place(base / "helipr", "Kaist", 10, rng, sensors=("Ouster",), **kw)
    write_synthetic_place(base / "other", "Kaist", 10, rng, sensors=("Velodyne",), **kw)
    return load_location(base / "helipr", "Kaist"), load_location(base / "other", "Kaist")


def _world(seq, i):
    pts = load_scan(seq.scan_paths[i], "benchmark")[:, :3].astype(np.float64)
    pose = seq.poses[i]
    return pts @ pose[:3, :3].T + pose[:3, 3]


def test_cross_overlap_equals_pairwise_eq3(two_roots):
    db, queries = two_roots
    cross = cross_overlap(db, queries)
    combined = cross.location
    assert combined.names == ["Kaist01-Ouster", "Kaist01-Velodyne"]
    m = cross.matrix.toarray()
    q_rows, db_cols = combined.slice_of("Kaist01-Velodyne"), combined.slice_of("Kaist01-Ouster")
    assert not m[db_cols].any() and not m[:, q_rows].any()  # only query rows x database columns
    block = m[q_rows, db_cols]
    for i, j in [(0, 0), (3, 3), (3, 4), (0, 9)]:
        expected = overlap(_world(queries.sequences[0], i), _world(db.sequences[0], j))
        assert block[i, j] == pytest.approx(expected, abs=1e-6)
    assert (np.diag(block) > 0.5).all()  # the same spot seen by both sensors


def test_alignment_moves_the_queries_into_the_database_frame(two_roots):
    db, queries = two_roots
    shift = np.eye(4)
    shift[:3, 3] = [500.0, 0.0, 0.0]  # far away: nothing within the gate
    assert cross_overlap(db, queries, alignment=shift).matrix.nnz == 0
    with pytest.raises(ValueError, match="4x4"):
        cross_overlap(db, queries, alignment=np.eye(3))


def test_cross_dataset_evaluation_runs_inter_pairs(two_roots):
    db, queries = two_roots
    cross = cross_overlap(db, queries)
    rng = np.random.default_rng(0)
    # Descriptor = place index one-hot: every query finds its own place first.
    desc = {s.name: np.eye(10) + rng.normal(0, 0.01, (10, 10)) for s in cross.location.sequences}
    result = evaluate_cross_dataset(desc, cross, method="oracle")
    assert [(p.database, p.query, p.intra) for p in result.pairs] == [
        ("Kaist01-Ouster", "Kaist01-Velodyne", False)
    ]
    assert result.pairs[0].recall[0] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="both the database and the query root"):
        combine_locations(db, db)


def test_evaluate_cross_command(two_roots, tmp_path):
    import json

    from typer.testing import CliRunner

    from helios_lpr.cli import app

    db, queries = two_roots
    rng = np.random.default_rng(1)
    desc = {
        s.name: np.eye(10) + rng.normal(0, 0.01, (10, 10))
        for s in [*db.sequences, *queries.sequences]
    }
    np.savez(tmp_path / "both.npz", **desc)
    out = tmp_path / "cross.json"
    args = ["evaluate-cross", db.sequences[0].root.parent, queries.sequences[0].root.parent,
            "--db-place", "Kaist", "--query-place", "Kaist", "--descriptors", tmp_path / "both.npz",
            "--json", out, "--save-overlap", tmp_path / "cross.npz"]  # fmt: skip
    result = CliRunner().invoke(app, [str(a) for a in args])
    assert result.exit_code == 0, result.output
    data = json.loads(out.read_text())
    assert data["pairs"][0]["query"] == "Kaist01-Velodyne"
    assert data["pairs"][0]["recall"][0] == 1.0
    assert (tmp_path / "cross.npz").is_file()
