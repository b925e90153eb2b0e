"""PlaceDatabase with several processes at once: writers, readers, a racing create, kill -9.

Small synthetic descriptors through `add_descriptors` of a handcrafted-method database, so each
process starts in about a second and the tests stay in the default suite.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from helios_lpr.places import PlaceDatabase

DIM = 16
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def _descriptors(n: int) -> np.ndarray:
    return np.random.default_rng(0).standard_normal((n, DIM)).astype(np.float32)


def _start(script: str, *args) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(script), *map(str, args)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=ENV,
    )


def _finish(proc: subprocess.Popen) -> str:
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    return out


# place i: descriptor row i of the seeded array, stamp i s, one sequence
_WRITER = """
    import sys
    import numpy as np
    from helios_lpr.places import PlaceDatabase

    path, n, save_every = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    desc = np.random.default_rng(0).standard_normal((n, 16)).astype(np.float32)
    ids = []
    if len(sys.argv) > 4:  # start together: wait for the test's go file (imports done)
        import os, time
        while not os.path.exists(sys.argv[4]):
            time.sleep(0.005)
    with PlaceDatabase.open(path, method="solid") as db:
        for i in range(n):
            ids += db.add_descriptors(desc[i : i + 1], [float(i)], ["Robot01-Ouster"])
            print(ids[-1], flush=True)
            if save_every and (i + 1) % save_every == 0:
                db.save_index()  # readers then trust the file and catch up from SQLite
    """


def test_two_writers_adding_the_same_places_store_each_once_with_the_same_ids(tmp_path):
    path, n, go = tmp_path / "db.sqlite", 600, tmp_path / "go"
    procs = [_start(_WRITER, path, n, 0, go) for _ in range(2)]
    time.sleep(1.0)
    go.touch()  # both race to create the file, then to add
    lists = [list(map(int, _finish(p).split())) for p in procs]
    assert lists[0] == lists[1] and len(set(lists[0])) == n
    with PlaceDatabase.open(path, method=None, readonly=True) as db:
        assert len(db) == n
        for i in (0, 77, n - 1):
            top = db.query_descriptor(_descriptors(n)[i], k=3, exclude_recent_s=0.0)
            assert top[0].id == lists[0][i] and top[0].distance == 0.0
            assert len({m.id for m in top}) == 3  # no place repeated


def test_readers_beside_a_writer_always_find_a_place_by_its_own_descriptor(tmp_path):
    path, n = tmp_path / "db.sqlite", 2000
    writer = _start(_WRITER, path, n, 40)
    seen_ids = [int(writer.stdout.readline()) for _ in range(5)]
    desc, rng, opens = _descriptors(n), np.random.default_rng(1), 0
    while (writer.poll() is None or opens < 5) and opens < 60:
        with PlaceDatabase.open(path, method=None, readonly=True) as db:
            ids = db.ids
            for row in rng.choice(len(ids), min(4, len(ids)), replace=False):
                top = db.query_descriptor(desc[ids[row] - 1], k=2, exclude_recent_s=0.0)
                assert (top[0].id, top[0].distance) == (int(ids[row]), 0.0)
            assert (ids == np.arange(1, len(ids) + 1)).all()  # one consistent version
        opens += 1
    _finish(writer)
    assert opens >= 5 and seen_ids == [1, 2, 3, 4, 5]


def test_readers_never_write_the_index_file(tmp_path):
    path = tmp_path / "db.sqlite"
    with PlaceDatabase.open(path, method="solid") as db:
        db.add_descriptors(_descriptors(10), np.arange(10.0), ["a"] * 10)
    index = path.with_name("db.sqlite.faiss")
    index.unlink()  # a reader would rebuild it in memory, not on disk
    with PlaceDatabase.open(path, method=None, readonly=True) as db:
        assert len(db) == 10
        with pytest.raises(ValueError, match="read-only"):
            db.add_descriptors(_descriptors(1), [99.0], ["a"])
    assert not index.exists()


_CREATOR = """
    import sys
    import numpy as np
    from helios_lpr.places import PlaceDatabase

    with PlaceDatabase.open(sys.argv[1], method="scancontext") as db:
        db.add_descriptors(np.ones((1, 16), np.float32), [0.0], ["a"])
    """


def test_a_query_racing_a_create_never_changes_the_recorded_method(tmp_path):
    path = tmp_path / "db.sqlite"
    creator = _start(_CREATOR, path)
    methods, deadline = [], time.monotonic() + 60
    while creator.poll() is None and time.monotonic() < deadline:
        try:
            with PlaceDatabase.open(path, method=None, readonly=True) as db:
                methods.append(db.method.name)
        except ValueError as exc:
            assert "no such place database" in str(exc)
    _finish(creator)
    with PlaceDatabase.open(path, method=None) as db:
        methods.append(db.method.name)
    assert set(methods) == {"scancontext"}


def test_opening_a_missing_database_without_a_method_creates_nothing(tmp_path):
    with pytest.raises(ValueError, match="no such place database"):
        PlaceDatabase.open(tmp_path / "none.sqlite", method=None)
    assert list(tmp_path.iterdir()) == []


def test_a_retried_add_returns_the_same_id_and_stores_nothing_new(tmp_path):
    with PlaceDatabase.open(tmp_path / "db.sqlite", method="solid") as db:
        first = db.add_descriptors(_descriptors(3), [0.0, 1.0, 2.0], ["a", "a", "b"])
        again = db.add_descriptors(_descriptors(4)[[1, 3]], [1.0, 5.0], ["a", "a"])
        assert (first, again, len(db)) == ([1, 2, 3], [2, 4], 4)
        assert db.add_descriptors(_descriptors(2), [7.0, 7.0], ["c", "c"]) == [5, 5]


def test_kill_during_add_then_a_retry_keeps_every_acknowledged_place_once(tmp_path):
    path, n = tmp_path / "db.sqlite", 100000
    writer = _start(_WRITER, path, n, 0)
    acknowledged = [int(writer.stdout.readline()) for _ in range(30)]
    os.kill(writer.pid, signal.SIGKILL)
    writer.communicate()
    desc = _descriptors(40)
    with PlaceDatabase.open(path, method=None) as db:
        assert set(acknowledged) <= set(db.ids.tolist())
        stored = len(db)  # the writer may have gone on past the 30 ids read before the kill
        retried = db.add_descriptors(desc, np.arange(40.0), ["Robot01-Ouster"] * 40)
        assert retried[:30] == acknowledged and retried == list(range(1, 41))
        assert len(db) == max(40, stored) == len(db.known_stamps())


_MERGER = """
    import sys
    import time
    from helios_lpr.places import PlaceDatabase, storage

    insert = storage.insert_places

    def reporting_insert(conn, rows):  # tells the test that the merge is under way
        out = insert(conn, rows)
        print("batch", flush=True)
        time.sleep(0.02)
        return out

    storage.insert_places = reporting_insert
    with PlaceDatabase.open(sys.argv[1], method=None) as target:
        with PlaceDatabase.open(sys.argv[2], method=None, readonly=True) as source:
            target.merge(source, batch=50)
    """


def test_kill_during_merge_then_a_retry_stores_every_place_once(tmp_path):
    source, target, n = tmp_path / "source.sqlite", tmp_path / "target.sqlite", 5000
    rng = np.random.default_rng(2)
    with PlaceDatabase.open(source, method="solid") as db:
        db.add_descriptors(rng.standard_normal((n, DIM)), np.arange(n * 1.0), ["b"] * n)
    with PlaceDatabase.open(target, method="solid") as db:
        db.add_descriptors(rng.standard_normal((8, DIM)), np.arange(8.0), ["a"] * 8)
    merger = _start(_MERGER, target, source)
    assert [merger.stdout.readline().strip() for _ in range(3)] == ["batch"] * 3
    os.kill(merger.pid, signal.SIGKILL)  # 150 of the 5000 places inserted, not committed
    merger.communicate()
    with PlaceDatabase.open(target, method=None) as db:
        assert len(db) == 8  # all or nothing
        with PlaceDatabase.open(source, method=None, readonly=True) as other:
            assert db.merge(other) == list(range(9, 9 + n))
            assert db.merge(other) == list(range(9, 9 + n))  # a second retry changes nothing
        assert len(db) == 8 + n == len(db.known_stamps())


@pytest.mark.slow
def test_two_places_add_commands_at_once_store_each_scan_once(tmp_path):
    from _places_scenes import write_location

    root = write_location(tmp_path / "town", 8)
    path = tmp_path / "db.sqlite"
    code = "import sys; from helios_lpr.cli import main; sys.argv[0] = 'helios'; main()"
    args = ["places", "add", path, root / "Town01-Ouster", "--method", "solid", "--no-progress"]
    procs = [_start(code, *args) for _ in range(2)]
    for proc in procs:
        _finish(proc)
    with PlaceDatabase.open(path, method=None, readonly=True) as db:
        assert len(db) == 8 == len(db.known_stamps())
