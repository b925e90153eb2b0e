"""The benchmark's test-set pickles: round trip, evaluation on them, the restricted unpickler."""

from __future__ import annotations

import os
import pickle

import numpy as np
import pytest
import scipy.sparse as sp

from _evaluation_helpers import make_location
from helios_lpr.config import EvalConfig
from helios_lpr.evaluation import evaluate
from helios_lpr.evaluation.pickles import (
    load_pickle,
    read_benchmark_pickles,
    write_benchmark_pickles,
)


def _case(rng):
    sizes = {
        f"Town01-{s}": n
        for s, n in zip(("Aeva", "Avia", "Ouster", "Velodyne"), (40, 38, 41, 39), strict=True)
    }
    loc = make_location("Town", sizes)
    n = len(loc)
    pos = np.concatenate(
        [np.arange(len(s)) % 15 + rng.normal(0, 0.4, len(s)) for s in loc.sequences]
    )
    ov = np.clip(1 - np.abs(pos[:, None] - pos[None, :]) / 2, 0, 1).astype(np.float32)
    ov[rng.random((n, n)) < 0.02] = 0.5  # values on the threshold stay negatives
    desc = {
        s.name: rng.normal(size=(len(s), 6)) + (np.arange(len(s)) % 15)[:, None]
        for s in loc.sequences
    }
    return loc, sp.csr_matrix(ov), desc


def test_pickles_round_trip_and_evaluate_identically(tmp_path, rng):
    loc, ov, desc = _case(rng)
    db_folders = ["Town01-Ouster", "Town01-Aeva"]
    query_folders = loc.names
    db_file, q_file = write_benchmark_pickles(loc, ov, db_folders, query_folders, tmp_path)
    sets = read_benchmark_pickles(db_file, q_file, root=tmp_path)
    assert sets.database_folders == ["Town01-Aeva", "Town01-Ouster"]  # sorted, as the benchmark
    assert sets.location.names == loc.names
    for ours, theirs in zip(loc.sequences, sets.location.sequences, strict=True):
        np.testing.assert_array_equal(ours.timestamps_ns, theirs.timestamps_ns)
        np.testing.assert_allclose(ours.positions_m, theirs.positions_m)
        assert theirs.scan_paths[0] == tmp_path / "data_validation" / ours.name / "LiDAR" / (
            f"{ours.timestamps_ns[0]}.bin"
        )
    # The 0/1 matrix marks exactly the > 0.5 entries of database columns.
    dense, got = ov.toarray(), sets.overlap.matrix.toarray()
    for db in db_folders:
        cols = loc.slice_of(db)
        np.testing.assert_array_equal(got[:, cols] > 0.5, dense[:, cols] > 0.5)
    cfg = EvalConfig(intra_min_database=5)
    a = evaluate(desc, ov, loc, cfg, pairs=sets.pairs)
    b = evaluate(desc, sets.overlap, sets.location, cfg, pairs=sets.pairs)
    assert len(a.pairs) == 8
    for pa, pb in zip(a.pairs, b.pairs, strict=True):
        assert (pa.database, pa.query, pa.num_evaluated) == (
            pb.database,
            pb.query,
            pb.num_evaluated,
        )
        assert pa.recall == pb.recall
    assert a.table == b.table


def test_pickle_layout_is_the_benchmarks(tmp_path, rng):
    loc, ov, _ = _case(rng)
    db_file, q_file = write_benchmark_pickles(
        loc, ov, ["Town01-Ouster", "Town01-Aeva"], ["Town01-Avia"], tmp_path
    )
    with open(db_file, "rb") as f:
        db_sets = pickle.load(f)
    with open(q_file, "rb") as f:
        q_sets = pickle.load(f)
    assert len(db_sets) == 2 and len(q_sets) == 1
    entry = q_sets[0][3]
    assert set(entry) == {"query", "x", "y", 0, 1}
    assert entry["query"].startswith("data_validation/Town01-Avia/LiDAR/")
    q_row = loc.slice_of("Town01-Avia").start + 3
    aeva = loc.slice_of("Town01-Aeva")  # database set 0 after sorting
    assert entry[0] == np.flatnonzero(ov.toarray()[q_row, aeva] > 0.5).tolist()


def test_numpy_scalars_from_pandas_rows_are_accepted(tmp_path):
    path = tmp_path / "db.pickle"
    rows = [
        {
            0: {
                "query": "data_validation/Town01-Ouster/LiDAR/1700000000000000000.bin",
                "x": np.float64(1.5),
                "y": np.float64(-2.0),
            }
        }
    ]
    with open(path, "wb") as f:
        pickle.dump(rows, f)
    assert load_pickle(path)[0][0]["x"] == 1.5


class _Evil:
    def __reduce__(self):
        return (os.system, ("echo pwned",))


def test_restricted_unpickler_refuses_code(tmp_path):
    path = tmp_path / "evil.pickle"
    with open(path, "wb") as f:
        pickle.dump([{0: _Evil()}], f)
    with pytest.raises((ValueError, pickle.UnpicklingError), match="system|refus|not allowed"):
        load_pickle(path)


def test_malformed_pickles_raise_clear_errors(tmp_path, rng):
    bad = tmp_path / "bad.pickle"
    with open(bad, "wb") as f:
        pickle.dump({"not": "a list"}, f)
    loc, ov, _ = _case(rng)
    db_file, q_file = write_benchmark_pickles(loc, ov, ["Town01-Ouster"], ["Town01-Aeva"], tmp_path)
    with pytest.raises(ValueError, match="expected a list of dicts"):
        read_benchmark_pickles(bad, q_file)
    with open(q_file, "rb") as f:
        q_sets = pickle.load(f)
    q_sets[0][2][0] = [10_000]  # a neighbour outside the database folder
    with open(q_file, "wb") as f:
        pickle.dump(q_sets, f)
    with pytest.raises(ValueError, match="outside Town01-Ouster"):
        read_benchmark_pickles(db_file, q_file)
