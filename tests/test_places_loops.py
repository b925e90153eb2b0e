"""`helios loops`: closures of a simulated two-session recording (bags), in all four forms, read
back; the verified ones join places that are near in truth."""

from __future__ import annotations

import csv

import numpy as np
import pytest
from typer.testing import CliRunner

pytest.importorskip("rosbags")

from helios_lpr.cli import app  # noqa: E402
from helios_lpr.io import list_sequences  # noqa: E402
from helios_lpr.io.bag_export import write_raw_sequence_bag  # noqa: E402
from helios_lpr.io.bags import open_bag  # noqa: E402


@pytest.fixture(scope="module")
def two_sessions(tmp_path_factory):
    from helios_lpr.simulation import simulate
    from helios_lpr.simulation.presets import DatasetSpec, PlaceSpec

    out = tmp_path_factory.mktemp("loops")
    spec = DatasetSpec("loops", (PlaceSpec("test", "Town", "town", 2, 30.0, 110.0),),
                       sensors=("Velodyne",))  # fmt: skip
    root = simulate(spec, out / "sim", progress=False, write_raw=True)
    bags = [write_raw_sequence_bag(root / "raw" / s, out / f"{s}.mcap", "mcap")
            for s in ("Town01", "Town02")]  # fmt: skip
    return out, bags


def test_loops_writes_csv_g2o_bag_and_picture_that_read_back(two_sessions):
    out, bags = two_sessions
    files = [out / "c.csv", out / "c.g2o", out / "c.mcap"]
    arguments = ["loops", *map(str, bags), "--db", str(out / "db.sqlite"), "--method", "solid",
                 "--plot", str(out / "c.png"), "--no-progress"]  # fmt: skip
    for path in files:
        arguments += ["--out", str(path)]
    result = CliRunner().invoke(app, arguments)
    assert result.exit_code == 0, result.output
    with files[0].open() as handle:
        rows = list(csv.DictReader(handle))
    verified = [r for r in rows if r["verified"] == "1"]
    assert verified, "the sessions start at the same place: at least one closure"
    where = {(s.name, int(t)): p[:3, 3] for s in list_sequences(out / "db_prepared")
             for t, p in zip(s.timestamps_ns, s.poses, strict=True)}  # fmt: skip
    for row in verified:
        query = where[(row["query_sequence"], int(row["query_stamp_ns"]))]
        match = where[(row["match_sequence"], int(row["match_stamp_ns"]))]
        assert np.linalg.norm(query - match) < 10.0
        pose = np.array([float(row[f"t{r}{c}"]) for r in range(4) for c in range(4)])
        assert np.allclose(pose.reshape(4, 4)[3], [0, 0, 0, 1])
    lines = files[1].read_text().splitlines()
    assert sum(line.startswith("VERTEX_SE3:QUAT ") for line in lines) == len(where)
    edges = [line.split() for line in lines if line.startswith("EDGE_SE3:QUAT ")]
    assert len(edges) == len(verified) and all(len(edge) == 3 + 7 + 21 for edge in edges)
    with open_bag(files[2]) as bag:
        counts = {topic: count for topic, (_, count) in bag.topics().items()}
        assert counts == {"/lio_loop/loop_closure_detection": len(verified),
                          "/loop_closures": len(rows)}  # fmt: skip
        (_, kind, raw) = next(bag.messages(["/lio_loop/loop_closure_detection"]))
        t_cur, t_prev = bag.deserialize(raw, kind).data
        assert t_cur == pytest.approx(int(verified[0]["query_stamp_ns"]) / 1e9)
        assert t_prev == pytest.approx(int(verified[0]["match_stamp_ns"]) / 1e9)
    assert (out / "c.png").stat().st_size > 1000


def test_loops_refuses_an_unknown_output_format_in_one_line(two_sessions, tmp_path):
    out, bags = two_sessions
    result = CliRunner().invoke(
        app, ["loops", str(bags[0]), "--db", str(tmp_path / "db.sqlite"), "--out", "c.txt"]
    )
    assert result.exit_code == 2 and "c.txt: unknown closure format" in result.output
    assert not (tmp_path / "db.sqlite").exists()


def test_places_add_and_query_take_bags_prepared_into_the_databases_folder(two_sessions, tmp_path):
    import json

    _, bags = two_sessions
    db = tmp_path / "map.sqlite"
    added = CliRunner().invoke(
        app, ["places", "add", str(db), str(bags[0]), "--method", "solid", "--no-progress"]
    )
    assert added.exit_code == 0, added.output
    prepared = list_sequences(tmp_path / "map_prepared")
    assert [s.name for s in prepared] == ["Town01-Velodyne"]
    assert f"added {len(prepared[0])} scans" in added.output
    query = ["places", "query", str(db), str(bags[1]), "--json", str(tmp_path / "q.json")]
    result = CliRunner().invoke(app, [*query, "--no-progress"])
    assert result.exit_code == 0, result.output
    queries = json.loads((tmp_path / "q.json").read_text())["queries"]
    town02 = [s for s in list_sequences(tmp_path / "map_prepared") if s.name == "Town02-Velodyne"]
    assert len(queries) == len(town02[0]) and all(q["matches"] for q in queries)
