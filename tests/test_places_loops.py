"""`helios loops`: closures of a simulated two-session recording (one bag per session, or both
sessions in one bag), in all four forms, read back; the verified ones join places that are near in
truth; the HTML report embeds the closure picture."""

from __future__ import annotations

import csv

import numpy as np
import pytest
from typer.testing import CliRunner

pytest.importorskip("rosbags")

from helios_lpr.cli import app  # noqa: E402
from helios_lpr.io import list_sequences  # noqa: E402
from helios_lpr.io.bag_export import write_raw_sequence_bag, write_raw_sessions_bag  # noqa: E402
from helios_lpr.io.bags import open_bag  # noqa: E402
from helios_lpr.places.loops import (  # noqa: E402
    Closure,
    LoopResult,
    read_closures_csv,
    read_g2o,
    write_closures,
    write_loops_report,
)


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
    return out, bags, root / "raw"


def _loops(bags, out, name: str, *extra: str):
    files = [out / f"{name}.csv", out / f"{name}.g2o", out / f"{name}.mcap"]
    arguments = ["loops", *map(str, bags), "--db", str(out / f"{name}.sqlite"), "--method",
                 "solid", "--no-progress", *extra]  # fmt: skip
    for path in files:
        arguments += ["--out", str(path)]
    return CliRunner().invoke(app, arguments), files


def _embedded_png(page) -> bytes:
    import base64
    import re

    found = re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', page.read_text())
    assert len(found) == 1, "one picture in the page"
    return base64.b64decode(found[0])


def test_loops_writes_csv_g2o_bag_and_picture_that_read_back(two_sessions):
    out, bags, _ = two_sessions
    result, files = _loops(bags, out, "c", "--plot", str(out / "c.png"), "--report",
                           str(out / "report"))  # fmt: skip
    assert result.exit_code == 0, result.output
    with files[0].open() as handle:
        rows = list(csv.DictReader(handle))
    verified = [r for r in rows if r["verified"] == "1"]
    assert verified, "the sessions start at the same place: at least one closure"
    where = {(s.name, int(t)): p[:3, 3] for s in list_sequences(out / "c_prepared")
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
    # the loaders give back what the CSV and the g2o file hold
    closures = read_closures_csv(files[0])
    assert [(c.query_stamp_ns, c.verified) for c in closures] == [
        (int(r["query_stamp_ns"]), r["verified"] == "1") for r in rows]  # fmt: skip
    vertices, g2o_edges = read_g2o(files[1])
    assert len(vertices) == len(where) and len(g2o_edges) == len(verified)
    for (_, _, pose, information), closure in zip(g2o_edges, [c for c in closures if c.verified],
                                                  strict=True):  # fmt: skip
        np.testing.assert_allclose(pose, closure.relative_pose, atol=1e-9)
        assert np.allclose(information, information.T) and information[0, 0] > 0
    # the HTML report: one self-contained page with the closure picture in it
    page = out / "report" / "report.html"
    assert str(page) in result.output
    assert _embedded_png(page) == (out / "report" / "closures.png").read_bytes()
    assert f"<td>all</td><td>{len(where)}</td><td>{len(rows)}</td><td>{len(verified)}</td>" in (
        page.read_text())  # fmt: skip


def test_loops_finds_the_revisits_of_several_sessions_recorded_in_one_bag(two_sessions):
    out, _, raw = two_sessions
    bag = write_raw_sessions_bag([raw / "Town01", raw / "Town02"], out / "one" / "Town01.mcap",
                                 "mcap")  # fmt: skip
    result, files = _loops([bag], out / "one", "c")
    assert result.exit_code == 0, result.output
    (sequence,) = list_sequences(out / "one" / "c_prepared")  # one topic: one sequence
    second = min(int(p.stem) for p in (raw / "Town02" / "LiDAR" / "Velodyne").glob("*.bin"))
    assert sequence.timestamps_ns.min() < second <= sequence.timestamps_ns.max()
    closures = read_closures_csv(files[0])
    across = [c for c in closures if c.verified and c.match_stamp_ns < second <= c.query_stamp_ns]
    assert across, "the second session's start revisits the first's"
    where = dict(zip(sequence.timestamps_ns.tolist(), sequence.positions_m, strict=True))
    for c in across:
        assert np.linalg.norm(where[c.query_stamp_ns] - where[c.match_stamp_ns]) < 10.0
    _, edges = read_g2o(files[1])
    assert len(edges) == sum(c.verified for c in closures)
    with open_bag(files[2]) as written:
        assert {t: n for t, (_, n) in written.topics().items()} == {
            "/lio_loop/loop_closure_detection": len(edges),
            "/loop_closures": len(closures),
        }


def test_sessions_of_one_bag_must_follow_each_other_in_time(two_sessions, tmp_path):
    _, _, raw = two_sessions
    with pytest.raises(ValueError, match="Town01: starts at .* before .*Town02 ends"):
        write_raw_sessions_bag([raw / "Town02", raw / "Town01"], tmp_path / "x.mcap", "mcap")
    assert not (tmp_path / "x.mcap").exists()


def _synthetic_result() -> LoopResult:
    """Two tracks side by side, one verified and one rejected closure between them."""
    vertices = {}
    for s, sequence in enumerate(("Yard01-Ouster", "Yard02-Ouster")):
        for k in range(5):
            pose = np.eye(4)
            pose[:2, 3] = (10.0 * k, 5.0 * s)
            vertices[(sequence, 1_000 + k)] = (len(vertices), pose)
    relative = np.eye(4)
    relative[1, 3] = 5.0
    closures = [
        Closure("Yard02-Ouster", 1_001, "Yard01-Ouster", 1_001, 0.8, True, relative),
        Closure("Yard02-Ouster", 1_004, "Yard01-Ouster", 1_000, 0.2, False, relative),
    ]
    return LoopResult(closures, vertices)


def test_the_html_report_embeds_the_picture_with_verified_and_rejected_edges_in_two_colours(
    tmp_path,
):
    import io

    import matplotlib.colors
    import matplotlib.image

    page = write_loops_report(_synthetic_result(), tmp_path / "report", notes={"k": 5})
    assert page == tmp_path / "report" / "report.html"
    text = page.read_text()
    assert "<td>Yard02-Ouster</td><td>5</td><td>2</td><td>1</td><td>1</td>" in text
    assert "<td>verified</td>" in text and "<td>rejected</td>" in text
    pixels = matplotlib.image.imread(io.BytesIO(_embedded_png(page)))[..., :3]
    hsv = matplotlib.colors.rgb_to_hsv(pixels)  # edges are blended (alpha): compare hues
    strong = hsv[..., 1] > 0.3
    for colour in ("tab:green", "tab:red"):  # the tracks are blue and orange
        hue = matplotlib.colors.rgb_to_hsv(np.array(matplotlib.colors.to_rgb(colour)))[0]
        near = np.minimum(np.abs(hsv[..., 0] - hue), 1.0 - np.abs(hsv[..., 0] - hue)) < 0.02
        assert (near & strong).sum() > 20, colour


def test_closures_written_as_csv_and_g2o_load_back(tmp_path):
    result = _synthetic_result()
    closures = read_closures_csv(write_closures(result, tmp_path / "c.csv"))
    assert closures[1].fitness == pytest.approx(0.2) and not closures[1].verified
    np.testing.assert_allclose(closures[0].relative_pose, result.closures[0].relative_pose)
    vertices, edges = read_g2o(write_closures(result, tmp_path / "c.g2o"))
    assert len(vertices) == 10 and [(i, j) for i, j, _, _ in edges] == [(1, 6)]
    np.testing.assert_allclose(vertices[6][:3, 3], [10.0, 5.0, 0.0])
    np.testing.assert_allclose(edges[0][3], np.diag([80.0] * 3 + [320.0] * 3))
    # a scan without a pose (a folder without poses.csv) still has its vertex: no edge dangles
    unposed = LoopResult(result.closures, {k: (v, None if v == 1 else pose)
                                           for k, (v, pose) in result.vertices.items()})
    text = write_closures(unposed, tmp_path / "u.g2o").read_text()
    assert text.startswith("# 1 vertices without a pose (identity initial estimate): 1\n")
    vertices, edges = read_g2o(tmp_path / "u.g2o")
    assert len(vertices) == 10 and len(edges) == 1
    np.testing.assert_array_equal(vertices[1], np.eye(4))
    (tmp_path / "bad.g2o").write_text("VERTEX_SE3:QUAT 0 1 2\n")
    with pytest.raises(ValueError, match="bad.g2o: line 1: not a g2o SE3 vertex"):
        read_g2o(tmp_path / "bad.g2o")


def test_loops_refuses_an_unknown_output_format_in_one_line(two_sessions, tmp_path):
    out, bags, _ = two_sessions
    result = CliRunner().invoke(
        app, ["loops", str(bags[0]), "--db", str(tmp_path / "db.sqlite"), "--out", "c.txt"]
    )
    assert result.exit_code == 2 and "c.txt: unknown closure format" in result.output
    assert not (tmp_path / "db.sqlite").exists()


def test_places_add_and_query_take_bags_prepared_into_the_databases_folder(two_sessions, tmp_path):
    import json

    _, bags, _ = two_sessions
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
