"""The benchmark protocol on hand-built descriptors and overlaps where every Recall@N is known."""

from __future__ import annotations

import json

import numpy as np
import pytest
import scipy.sparse as sp

from _evaluation_helpers import make_location
from helios_lpr.config import EvalConfig
from helios_lpr.evaluation import evaluate
from helios_lpr.evaluation.protocol import table_layout


def _overlap(location, entries: dict[tuple[str, int, str, int], float]) -> sp.csr_matrix:
    """Sparse (N, N) overlap from {(query folder, row, db folder, row): value}."""
    n = len(location)
    dense = np.zeros((n, n), np.float32)
    for (qf, qi, df, di), v in entries.items():
        dense[location.slice_of(qf).start + qi, location.slice_of(df).start + di] = v
    return sp.csr_matrix(dense)


def _inter_case():
    loc = make_location("Town", {"Town01-Ouster": 4, "Town02-Aeva": 5})
    desc = {
        "Town01-Ouster": np.array([[0.0], [10.0], [20.0], [30.0]]),
        # q0 -> db0 rank 0; q1 (19): 20,10,30,0 -> db3 rank 2; q2 (31): 30,20,10,0 -> db0 rank 3;
        # q3: best overlap exactly 0.5 (not > 0.5): no true neighbour;
        # q4 (5): tie between 0 and 10 -> db1 at rank 1.
        "Town02-Aeva": np.array([[1.0], [19.0], [31.0], [100.0], [5.0]]),
    }
    ov = {
        ("Town02-Aeva", 0, "Town01-Ouster", 0): 0.9,
        ("Town02-Aeva", 1, "Town01-Ouster", 3): 0.51,
        ("Town02-Aeva", 2, "Town01-Ouster", 0): 0.7,
        ("Town02-Aeva", 3, "Town01-Ouster", 3): 0.5,
        ("Town02-Aeva", 4, "Town01-Ouster", 1): 0.6,
    }
    return loc, desc, _overlap(loc, ov)


def test_inter_pair_recall_matches_hand_computation():
    loc, desc, ov = _inter_case()
    result = evaluate(desc, ov, loc, pairs=[("Town01-Ouster", "Town02-Aeva")])
    pair = result.pair("Town01-Ouster", "Town02-Aeva")
    assert not pair.intra
    assert pair.num_evaluated == 4  # q3 skipped: 0.5 is not > 0.5
    # first ranks 0, 2, 3, 1 -> hits per rank [1, 1, 1, 1]
    expected = [0.25, 0.5, 0.75] + [1.0] * 27
    assert pair.recall == pytest.approx(expected)
    assert len(pair.recall) == 30
    np.testing.assert_array_equal(pair.outcomes.first_rank, [0, 2, 3, -1, 1])


def test_ties_are_broken_by_database_index():
    loc, desc, ov = _inter_case()
    # q4 = 5 is equidistant from db0 = 0 and db1 = 10: db0 comes first whatever the backend.
    for retriever_index in ("flat", "hnsw", "ivf"):
        result = evaluate(
            desc,
            ov,
            loc,
            EvalConfig(retrieval_index=retriever_index),
            pairs=[("Town01-Ouster", "Town02-Aeva")],
        )
        outcomes = result.pairs[0].outcomes
        assert outcomes.top1_index[4] == 0
        assert outcomes.first_rank[4] == 1
    # Exact duplicates in the database tie too: the lower row wins.
    desc_dup = dict(desc, **{"Town01-Ouster": np.array([[0.0], [19.5], [19.5], [30.0]])})
    result = evaluate(desc_dup, ov, loc, pairs=[("Town01-Ouster", "Town02-Aeva")])
    assert result.pairs[0].outcomes.top1_index[1] == 1


def test_threshold_is_configurable_for_the_homogeneous_protocol():
    loc, desc, ov = _inter_case()
    result = evaluate(
        desc, ov, loc, EvalConfig(positive_overlap=0.8), pairs=[("Town01-Ouster", "Town02-Aeva")]
    )
    pair = result.pairs[0]
    assert pair.num_evaluated == 1  # only q0 (0.9) has a neighbour above 0.8
    assert pair.recall == pytest.approx([1.0] * 30)


def _intra_case():
    # 20 scans, 10 s apart: t = 0..190 s; scan i has descriptor i (nearest = temporal neighbours).
    loc = make_location("Town", {"Town01-Ouster": 20})
    desc = {"Town01-Ouster": np.arange(20, dtype=np.float64)[:, None]}
    ov = {}
    for i in range(1, 20):  # consecutive scans overlap: excluded by the 30 s window
        ov[("Town01-Ouster", i, "Town01-Ouster", i - 1)] = 0.9
    ov[("Town01-Ouster", 12, "Town01-Ouster", 2)] = 0.6  # database j <= 8: rank of 2 = 6
    ov[("Town01-Ouster", 15, "Town01-Ouster", 11)] = 0.7  # j <= 11: rank 0
    ov[("Town01-Ouster", 9, "Town01-Ouster", 3)] = 0.8  # database j <= 5: rank 2
    ov[("Town01-Ouster", 8, "Town01-Ouster", 1)] = 0.9  # t = 80 s: inside the warm-up
    return loc, desc, _overlap(loc, ov)


def test_intra_pair_applies_warmup_exclusion_and_size_guard():
    loc, desc, ov = _intra_case()
    cfg = EvalConfig(intra_min_database=5)
    pair = evaluate(desc, ov, loc, cfg, pairs=[("Town01-Ouster", "Town01-Ouster")]).pairs[0]
    assert pair.intra
    # Considered: t >= 90 s (i >= 9) with >= 5 scans older than t - 30 s (i - 3 >= 5).
    np.testing.assert_array_equal(np.sort(pair.outcomes.query_index), np.arange(9, 20))
    assert pair.num_evaluated == 3  # queries 9, 12, 15; the i-1 neighbours are too recent
    expected = np.zeros(30)
    for rank in (2, 6, 0):
        expected[rank:] += 1 / 3
    assert pair.recall == pytest.approx(expected.tolist())


def test_intra_exclusion_changes_the_answer():
    loc, desc, ov = _intra_case()
    with_window = evaluate(
        desc, ov, loc, EvalConfig(intra_min_database=5), pairs=[("Town01-Ouster", "Town01-Ouster")]
    ).pairs[0]
    no_window = evaluate(
        desc,
        ov,
        loc,
        EvalConfig(intra_min_database=5, intra_exclude_s=0.0),
        pairs=[("Town01-Ouster", "Town01-Ouster")],
    ).pairs[0]
    # Without the window every considered query finds scan i-1 (distance 1) at rank 0.
    assert no_window.recall[0] == pytest.approx(1.0)
    assert with_window.recall[0] == pytest.approx(1 / 3)


def test_intra_size_guard_and_default_minimum():
    loc, desc, ov = _intra_case()
    stricter = evaluate(
        desc, ov, loc, EvalConfig(intra_min_database=7), pairs=[("Town01-Ouster", "Town01-Ouster")]
    ).pairs[0]
    assert stricter.outcomes.query_index.min() == 10  # query 9 has only 6 older scans
    assert stricter.num_evaluated == 2
    # The benchmark's minimum of 30 older scans leaves nothing in a 20-scan folder: recall None.
    default = evaluate(desc, ov, loc, pairs=[("Town01-Ouster", "Town01-Ouster")]).pairs[0]
    assert default.recall is None and default.num_evaluated == 0
    assert default.num_queries == 0 and default.f1_max == 0.0
    assert default.to_json(detail=True)["num_queries"] == 0


def test_intra_with_long_folder_matches_per_query_brute_force(rng):
    """The chunked intra search equals a per-query search of each prefix."""
    n = 400
    loc = make_location("Town", {"Town01-Aeva": n}, dt_s=1.0)
    desc = {"Town01-Aeva": rng.normal(size=(n, 4))}
    dense = (rng.random((n, n)) > 0.97).astype(np.float32)
    cfg = EvalConfig()
    pair = evaluate(
        desc, sp.csr_matrix(dense), loc, cfg, pairs=[("Town01-Aeva", "Town01-Aeva")]
    ).pairs[0]
    d = desc["Town01-Aeva"]
    ranks = {}
    for i in range(90, n):  # t = i s; warm-up 90 s, database j < i - 30
        m = i - 30
        if m < 30 or not dense[i, :m].any():
            continue
        order = np.argsort(((d[:m] - d[i]) ** 2).sum(1), kind="stable")[:30]
        hit = np.flatnonzero(dense[i, order] > 0.5)
        ranks[i] = int(hit[0]) if hit.size else -1
    got = dict(
        zip(pair.outcomes.query_index.tolist(), pair.outcomes.first_rank.tolist(), strict=True)
    )
    assert pair.num_evaluated == len(ranks)
    assert {i: got[i] for i in ranks} == ranks


def _town_location(rng, sessions=(1, 2, 3)):
    sensors = ("Aeva", "Avia", "Ouster", "Velodyne")
    sizes = {f"Town{s:02d}-{x}": int(rng.integers(30, 60)) for s in sessions for x in sensors}
    return make_location("Town", sizes)


def _random_case(loc, rng, dim=8):
    # 1-D places along a loop of 20 scans (200 s), so intra pairs have revisits too.
    n = len(loc)
    places = [np.arange(len(s)) % 20 + rng.normal(0, 0.5, len(s)) for s in loc.sequences]
    pos = np.concatenate(places)
    dense = np.clip(1 - np.abs(pos[:, None] - pos[None, :]) / 2.5, 0, 1).astype(np.float32)
    desc = {
        s.name: p[:, None] + rng.normal(0, 1.0, (len(s), dim))
        for s, p in zip(loc.sequences, places, strict=True)
    }
    return desc, sp.csr_matrix(dense), n


def test_table_cells_are_unweighted_means_over_pairs(rng):
    loc = _town_location(rng)
    desc, ov, _ = _random_case(loc, rng)
    result = evaluate(desc, ov, loc, EvalConfig(intra_min_database=5))
    assert len(result.pairs) == 2 * 12  # 2 databases x every folder of the place
    for db_sensor in ("Ouster", "Aeva"):
        for width, sensors in (("Narrow", ("Aeva", "Avia")), ("Wide", ("Ouster", "Velodyne"))):
            queries = [f"Town{s:02d}-{x}" for s in (1, 2, 3) for x in sensors]
            pairs = [result.pair(f"Town01-{db_sensor}", q) for q in queries]
            assert len(pairs) == 6 and all(p.recall is not None for p in pairs)
            expected = np.mean([p.recall for p in pairs], axis=0)
            np.testing.assert_allclose(result.table[db_sensor][width], expected)
            weighted = np.average(
                [p.recall for p in pairs], axis=0, weights=[p.num_evaluated for p in pairs]
            )
            assert not np.allclose(weighted, expected)  # sizes differ: the weighting matters
    out = json.loads(json.dumps(result.to_json()))
    assert set(out) == {"pairs", "table"}
    assert set(out["pairs"][0]) == {"database", "query", "recall"}
    assert set(out["table"]) == {"Ouster", "Aeva"}
    assert all(len(v) == 30 for cell in out["table"].values() for v in cell.values())


def test_bridge_groups_pair_sessions_one_four_and_two_three(rng):
    sizes = {
        f"Bridge{s:02d}-{x}": 35
        for s in (1, 2, 3, 4)
        for x in ("Aeva", "Avia", "Ouster", "Velodyne")
    }
    loc = make_location("Bridge", sizes)
    desc, ov, _ = _random_case(loc, rng)
    result = evaluate(desc, ov, loc, EvalConfig(intra_min_database=5))
    assert set(result.tables) == {"Bridge01", "Bridge02"}
    assert {p.database for p in result.pairs} == {
        "Bridge01-Ouster",
        "Bridge01-Aeva",
        "Bridge02-Ouster",
        "Bridge02-Aeva",
    }
    cell = result.cells["Bridge02"]["Ouster"]["Wide"]
    assert sorted(q for _, q in cell) == [
        "Bridge02-Ouster",
        "Bridge02-Velodyne",
        "Bridge03-Ouster",
        "Bridge03-Velodyne",
    ]
    expected = np.mean([result.pair(d, q).recall for d, q in cell], axis=0)
    np.testing.assert_allclose(result.tables["Bridge02"]["Ouster"]["Wide"], expected)
    assert "tables" in result.to_json() and "table" not in result.to_json()
    with pytest.raises(ValueError, match="groups"):
        _ = result.table
    # An explicit grouping overrides the default.
    layouts = table_layout(loc, EvalConfig(), {"All": [1, 2, 3, 4]})
    assert layouts[0].databases == {"Ouster": "Bridge01-Ouster", "Aeva": "Bridge01-Aeva"}


def test_intra_pairs_are_detected_by_folder_not_position(rng):
    loc = _town_location(rng)
    desc, ov, _ = _random_case(loc, rng)
    result = evaluate(desc, ov, loc, EvalConfig(intra_min_database=5))
    intra = {(p.database, p.query) for p in result.pairs if p.intra}
    assert intra == {("Town01-Ouster", "Town01-Ouster"), ("Town01-Aeva", "Town01-Aeva")}
    # Same session, other sensor: inter, no exclusion -> every query of the folder is considered.
    same_session = result.pair("Town01-Ouster", "Town01-Velodyne")
    assert same_session.num_queries == len(loc.sequences[loc.names.index("Town01-Velodyne")])


def test_descriptor_count_mismatch_is_a_clear_error():
    loc, desc, ov = _inter_case()
    bad = dict(desc, **{"Town02-Aeva": desc["Town02-Aeva"][:4]})
    with pytest.raises(ValueError, match="Town02-Aeva: 4 rows but the folder has 5 scans"):
        evaluate(bad, ov, loc, pairs=[("Town01-Ouster", "Town02-Aeva")])


def test_nan_descriptors_are_a_clear_error():
    loc, desc, ov = _inter_case()
    bad = {k: v.copy() for k, v in desc.items()}
    bad["Town01-Ouster"][2, 0] = np.nan
    with pytest.raises(ValueError, match=r"descriptors of Town01-Ouster: 1 descriptor row.*\[2\]"):
        evaluate(bad, ov, loc, pairs=[("Town01-Ouster", "Town02-Aeva")])


def test_wrong_overlap_shape_is_a_clear_error():
    loc, desc, ov = _inter_case()
    with pytest.raises(ValueError, match=r"shape \(8, 8\).*9 scans"):
        evaluate(desc, ov[:8, :8], loc, pairs=[("Town01-Ouster", "Town02-Aeva")])


def test_overlap_with_other_folders_is_a_clear_error():
    loc, desc, ov = _inter_case()

    class Om:  # an OverlapMatrix-like object from another place
        matrix = ov
        names = ["Town01-Ouster", "Town03-Aeva"]
        counts = [4, 5]

    with pytest.raises(ValueError, match="do not match the place's folders"):
        evaluate(desc, Om(), loc, pairs=[("Town01-Ouster", "Town02-Aeva")])


def test_missing_folder_and_dimension_mismatch_are_clear_errors():
    loc, desc, ov = _inter_case()
    with pytest.raises(ValueError, match="no descriptors for folder 'Town02-Aeva'"):
        evaluate(
            {"Town01-Ouster": desc["Town01-Ouster"]},
            ov,
            loc,
            pairs=[("Town01-Ouster", "Town02-Aeva")],
        )
    wide = dict(desc, **{"Town02-Aeva": np.zeros((5, 3))})
    with pytest.raises(ValueError, match="dimensions differ"):
        evaluate(wide, ov, loc, pairs=[("Town01-Ouster", "Town02-Aeva")])
    with pytest.raises(ValueError, match="not part of place"):
        evaluate(desc, ov, loc, pairs=[("Town01-Ouster", "Town09-Aeva")])


def test_dense_overlap_and_custom_retriever_are_accepted():
    loc, desc, ov = _inter_case()

    class Reverse:  # ranks the database backwards: checks that a retriever's order is used
        def search(self, db, queries, k):
            idx = np.tile(np.arange(len(db))[::-1], (len(queries), 1))[:, :k]
            return idx, np.zeros(idx.shape, np.float32)

    result = evaluate(
        desc, ov.toarray(), loc, retriever=Reverse(), pairs=[("Town01-Ouster", "Town02-Aeva")]
    )
    # Order 3, 2, 1, 0: q0 -> db0 rank 3, q1 -> db3 rank 0, q2 -> db0 rank 3, q4 -> db1 rank 2.
    np.testing.assert_array_equal(result.pairs[0].outcomes.first_rank, [3, 0, 3, -1, 2])
