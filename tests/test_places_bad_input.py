"""PlaceDatabase and `helios places` on bad input: files that are not ours, NaN, degenerate
clouds, a full disk, read-only media, out-of-range options (one `error:` line, exit 2)."""

from __future__ import annotations

import sqlite3

import numpy as np
import pytest
from typer.testing import CliRunner

from _places_scenes import write_location
from helios_lpr.cli import app
from helios_lpr.io import load_scan, load_sequence
from helios_lpr.places import PlaceDatabase, storage
from helios_lpr.places.verify import PreparedCloud, prepare_cloud, register

runner = CliRunner()
DIM = 16


def refused(args: list, *fragments: str) -> str:
    """`helios ARGS` exits 2 with one `error:` line holding every fragment, no traceback."""
    result = runner.invoke(app, [str(a) for a in args])
    assert result.exit_code == 2, (result.output, result.exception)
    errors = [line for line in result.output.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "Traceback" not in result.output, result.output
    for fragment in fragments:
        assert fragment in errors[0], errors[0]
    return errors[0]


@pytest.fixture(scope="module")
def town(tmp_path_factory):
    return write_location(tmp_path_factory.mktemp("town"), 6)


def _paths(folder):
    return load_sequence(folder).scan_paths


def _db(path, n=6, seed=0):
    rng = np.random.default_rng(seed)
    db = PlaceDatabase.open(path, method="solid")
    db.add_descriptors(rng.standard_normal((n, DIM)), np.arange(float(n)), ["a"] * n)
    return db


# ------------------------------------------------------------------------------ foreign files
def test_an_empty_file_is_refused_and_left_as_it_is(tmp_path):
    path = tmp_path / "db.sqlite"
    path.touch()
    for method in ("solid", None):
        with pytest.raises(ValueError, match="empty file"):
            PlaceDatabase.open(path, method=method)
    assert path.stat().st_size == 0


def test_a_foreign_sqlite_database_is_refused_and_left_as_it_is(tmp_path):
    path = tmp_path / "other.sqlite"
    conn = sqlite3.connect(path)
    conn.execute("CREATE TABLE songs (title TEXT)")
    conn.commit()
    conn.close()
    before = path.read_bytes()
    with pytest.raises(ValueError, match=r"not a place database .*\['songs'\]"):
        PlaceDatabase.open(path, method="solid")
    assert path.read_bytes() == before


def test_a_text_file_is_refused(tmp_path):
    path = tmp_path / "notes.sqlite"
    path.write_text("hello " * 200)
    with pytest.raises(ValueError, match="not a place database"):
        PlaceDatabase.open(path, method=None)


def test_a_table_without_its_descriptor_column_is_a_clear_error(tmp_path):
    path = tmp_path / "db.sqlite"
    _db(path).close()
    conn = sqlite3.connect(path)
    conn.execute("ALTER TABLE places DROP COLUMN descriptor")
    conn.commit()
    conn.close()
    with pytest.raises(ValueError, match="no column descriptor"):
        PlaceDatabase.open(path, method=None)
    refused(["places", "query", path, tmp_path, "--json", tmp_path / "q.json"], "descriptor")


# ------------------------------------------------------------------------------- NaN and inf
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_descriptors_are_refused_on_add(tmp_path, bad):
    with _db(tmp_path / "db.sqlite") as db:
        desc = np.ones((2, DIM))
        desc[1, 3] = bad
        with pytest.raises(ValueError, match="NaN or inf"):
            db.add_descriptors(desc, [10.0, 11.0], ["b", "b"])
        assert len(db) == 6
        with pytest.raises(ValueError, match="NaN or inf"):
            db.query_descriptor(desc[1])


def _poison(path, place_id: int) -> None:
    """Write a NaN descriptor straight into SQLite (as another tool might) and drop the index."""
    conn = sqlite3.connect(path)
    blob = np.full(DIM, np.nan, "<f4").tobytes()
    conn.execute("UPDATE places SET descriptor = ? WHERE id = ?", (blob, place_id))
    conn.commit()
    conn.close()
    path.with_name(path.name + ".faiss").unlink(missing_ok=True)


def test_non_finite_descriptors_stored_in_sqlite_are_refused_on_rebuild_and_merge(tmp_path):
    bad, good = tmp_path / "bad.sqlite", tmp_path / "good.sqlite"
    _db(bad).close()
    _poison(bad, 4)
    with pytest.raises(ValueError, match=r"NaN or inf \(place ids \[4\]\)"):
        PlaceDatabase.open(bad, method=None)
    conn = sqlite3.connect(bad)  # a source that is already open: the merge reads it again
    with _db(good, seed=1) as target, _db(tmp_path / "src.sqlite", seed=2) as source:
        source._conn.execute(
            "UPDATE places SET descriptor = ? WHERE id = 2",
            (np.full(DIM, np.inf, "<f4").tobytes(),),
        )
        with pytest.raises(ValueError, match="NaN or inf"):
            target.merge(source)
        assert len(target) == 6
    conn.close()
    with PlaceDatabase.open(good, method=None) as db:
        assert len(db) == 6


def test_stamps_must_be_finite(tmp_path):
    with _db(tmp_path / "db.sqlite") as db:
        with pytest.raises(ValueError, match="stamps must be finite"):
            db.add_descriptors(np.ones((1, DIM)), [np.nan], ["a"])


# ------------------------------------------------------------------- geometric verification
def _line(rng: np.random.Generator) -> np.ndarray:
    x = np.linspace(-50, 50, 8000)
    return np.column_stack([x, rng.normal(0, 0.05, 8000), rng.normal(0, 0.05, 8000)])


def _disc(rng: np.random.Generator) -> np.ndarray:
    r, a = 50 * np.sqrt(rng.uniform(0, 1, 8000)), rng.uniform(0, 2 * np.pi, 8000)
    return np.column_stack([r * np.cos(a), r * np.sin(a), rng.normal(0, 0.02, 8000)])


def test_degenerate_clouds_score_zero_before_registration(town):
    rng = np.random.default_rng(0)
    real = prepare_cloud(load_scan(_paths(town / "Town01-Ouster")[2], "benchmark"))
    scene = PreparedCloud(real)
    assert scene.degenerate == ""
    for shape, reason in ((_line(rng), "linear"), (_disc(rng), "planar"), (real[:50], "points")):
        cloud = PreparedCloud(prepare_cloud(shape))
        assert reason in cloud.degenerate
        for pair in ((cloud, scene), (scene, cloud)):
            result = register(*pair)
            assert result.score == 0.0 and reason in result.rejected


def test_a_line_place_never_outscores_a_real_match_in_a_verified_query(tmp_path, town):
    scans = [load_scan(p, "benchmark") for p in _paths(town / "Town01-Ouster")]
    rng = np.random.default_rng(1)
    with PlaceDatabase.open(tmp_path / "db.sqlite", method="solid") as db:
        for i, scan in enumerate(scans):
            db.add(scan, 10.0 * i, "Town01-Ouster")
        db.add(_line(rng), 0.0, "Line")
        db.add(_disc(rng), 0.0, "Disc")
        matches = db.query(scans[3], k=len(db), exclude_recent_s=0.0, verify=True)
    scores = {m.sequence: m.score for m in matches if m.sequence in ("Line", "Disc")}
    assert scores == {"Line": 0.0, "Disc": 0.0}
    assert matches[0].sequence == "Town01-Ouster" and matches[0].score > 0.3


# ---------------------------------------------------------------------- disk full, read-only
def test_a_full_disk_during_add_is_a_clear_error_and_the_data_survives(tmp_path):
    path = tmp_path / "db.sqlite"
    with _db(path) as db:
        pages = db._conn.execute("PRAGMA page_count").fetchone()[0]
        db._conn.execute(f"PRAGMA max_page_count = {pages + 1}")  # SQLITE_FULL on growth
        big = [np.random.default_rng(3).uniform(-100, 100, (30000, 3))]
        with pytest.raises(OSError, match="full.*nothing of this call was stored"):
            db.add_descriptors(np.ones((1, DIM)), [50.0], ["a"], clouds_m=big)
        assert len(db) == 6
        db._conn.execute("PRAGMA max_page_count = 1073741823")
        assert db.add_descriptors(np.ones((1, DIM)), [50.0], ["a"], clouds_m=big) == [7]
    with PlaceDatabase.open(path, method=None) as db:
        assert len(db) == 7


def test_read_only_media_is_named_and_a_read_only_open_still_queries(tmp_path, monkeypatch):
    path = tmp_path / "db.sqlite"
    _db(path).close()
    monkeypatch.setattr(storage, "folder_writable", lambda _: False)  # root ignores chmod
    with pytest.raises(OSError, match="not writable .read-only media"):
        PlaceDatabase.open(path, method=None)
    with PlaceDatabase.open(path, method=None, readonly=True) as db:
        assert db.query_descriptor(np.random.default_rng(0).standard_normal(DIM))[0].id == 1


# ---------------------------------------------------------------------------------- the CLI
@pytest.mark.parametrize("value", ["nan", "-1"])
def test_query_refuses_a_nan_or_negative_exclusion_window(tmp_path, town, value):
    path = tmp_path / "db.sqlite"
    _db(path).close()
    args = ["places", "query", path, town / "Town01-Ouster", "--json", tmp_path / "q.json"]
    refused([*args, "--exclude-recent-s", value], "--exclude-recent-s", value)
    with _db(path) as db, pytest.raises(ValueError, match="exclude_recent_s"):
        db.query_descriptor(np.ones(DIM), exclude_recent_s=float(value))


def test_a_refused_add_creates_no_file(tmp_path, town):
    path = tmp_path / "new" / "db.sqlite"
    refused(["places", "add", path, town / "Town01-Ouster", "--method", "sold"], "sold")
    refused(["places", "add", path, tmp_path / "missing-Ouster"], "missing-Ouster")
    assert not path.exists() and not path.parent.exists()


def test_query_checks_the_json_path_before_any_query(tmp_path, town):
    (tmp_path / "file.txt").write_text("x")
    out = tmp_path / "file.txt" / "q.json"
    # a missing database would fail later: the --json check comes first
    refused(
        ["places", "query", tmp_path / "none.sqlite", town / "Town01-Ouster", "--json", out],
        "file.txt",
        "not a folder",
    )


def test_add_of_one_folder_twice_stores_its_scans_once(tmp_path, town):
    path, folder = tmp_path / "db.sqlite", town / "Town01-Ouster"
    result = runner.invoke(
        app,
        [
            "places",
            "add",
            str(path),
            str(folder),
            str(folder),
            "--method",
            "solid",
            "--no-progress",
            "--no-clouds",
        ],
    )
    assert result.exit_code == 0, result.output
    assert "added 6 scans" in result.output and "holds 6 places" in result.output
    with PlaceDatabase.open(path, method=None) as db:
        assert {m.sensor for m in db.query(load_scan(_paths(folder)[0], "benchmark"), k=6)} == {
            "Ouster"
        }


def test_evaluate_refuses_a_rerank_depth_above_top_k(tmp_path):
    refused(
        ["evaluate", tmp_path, "--place", "Town", "--method", "solid", "--rerank", "100"],
        "--rerank 100",
        "30 candidates",
    )


# ------------------------------------------------------------------------- schema 1 files
_SCHEMA_1 = """
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE places (id INTEGER PRIMARY KEY AUTOINCREMENT, sequence TEXT NOT NULL,
    stamp_s REAL NOT NULL, descriptor BLOB NOT NULL, pose BLOB, cloud BLOB);
CREATE INDEX places_by_sequence ON places (sequence, stamp_s);
"""


def _schema_1(path, stamps):
    conn = sqlite3.connect(path)
    conn.executescript(_SCHEMA_1)
    meta = {"schema": "1", "method": "solid", "identity": "solid", "weights": "", "dim": str(DIM)}
    conn.executemany("INSERT INTO meta VALUES (?, ?)", list(meta.items()))
    blob = np.ones(DIM, "<f4").tobytes()
    conn.executemany(
        "INSERT INTO places (sequence, stamp_s, descriptor) VALUES ('a', ?, ?)",
        [(s, blob) for s in stamps],
    )
    conn.commit()
    conn.close()


def test_a_schema_1_database_is_read_as_it_is_and_upgraded_by_a_writer(tmp_path):
    path = tmp_path / "old.sqlite"
    _schema_1(path, [0.0, 1.0])
    with PlaceDatabase.open(path, method=None, readonly=True) as db:
        assert db.query_descriptor(np.ones(DIM), k=1)[0].robot == ""
    with PlaceDatabase.open(path, method=None) as db:  # upgraded: robot, sensor, unique places
        assert db.add_descriptors(np.ones((2, DIM)), [1.0, 2.0], ["a", "a"], sensor="Avia") == [
            2,
            3,
        ]
    conn = sqlite3.connect(path)
    assert conn.execute("SELECT value FROM meta WHERE key = 'schema'").fetchone() == ("2",)
    assert conn.execute("SELECT sensor FROM places WHERE id = 3").fetchone() == ("Avia",)


def test_a_schema_1_database_holding_a_place_twice_is_refused_with_the_reason(tmp_path):
    path = tmp_path / "old.sqlite"
    _schema_1(path, [0.0, 0.0])
    with pytest.raises(ValueError, match="stored twice"):
        PlaceDatabase.open(path, method=None)
