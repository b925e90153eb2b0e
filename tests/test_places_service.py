"""`helios serve` + `PlaceDatabase.open("http://...")`: same answers as the file, tokens, limits."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("fastapi")
httpx = pytest.importorskip("httpx")

from typer.testing import CliRunner  # noqa: E402

from _places_scenes import write_location  # noqa: E402
from _places_service import serving  # noqa: E402
from helios_lpr.cli import app  # noqa: E402
from helios_lpr.io import load_scan, load_sequence  # noqa: E402
from helios_lpr.places import PlaceDatabase  # noqa: E402
from helios_lpr.places.tokens import add_token  # noqa: E402

runner = CliRunner()
DIM = 16


@pytest.fixture(scope="module")
def town(tmp_path_factory):
    root = write_location(tmp_path_factory.mktemp("town"), 6)
    return {
        name: [load_scan(p, "benchmark") for p in load_sequence(root / name).scan_paths]
        for name in ("Town01-Ouster", "Town02-Velodyne")
    } | {"root": root}


@pytest.fixture()
def tokens(tmp_path):
    path = tmp_path / "tokens.json"
    return path, add_token(path, "car1", "write"), add_token(path, "viewer", "read")


def _town_db(path, town):
    db = PlaceDatabase.open(path, method="solid")
    for i, scan in enumerate(town["Town01-Ouster"]):
        db.add(scan, 10.0 * i, "Town01-Ouster", sensor="Ouster")
    return db


def _key(matches):
    return [(m.id, m.sequence, m.stamp_s, m.distance, m.score) for m in matches]


def test_the_http_client_gives_the_same_matches_as_the_file(tmp_path, town, tokens):
    path, write, _ = tokens
    with _town_db(tmp_path / "db.sqlite", town) as db, serving(db, path) as url:
        with PlaceDatabase.open(url, token=write) as client:
            assert len(client) == len(db) == 6 and client.method.identity == "solid"
            for scan in town["Town02-Velodyne"][::2]:
                for verify in (False, True):
                    remote = client.query(scan, k=4, verify=verify)
                    assert _key(remote) == _key(db.query(scan, k=4, verify=verify))
            rel = client.query(town["Town02-Velodyne"][3], k=1, verify=True)[0].relative_pose
            assert rel.shape == (4, 4)


def test_code_written_for_a_file_runs_against_the_service(tmp_path, town, tokens):
    path, write, _ = tokens
    rng = np.random.default_rng(0)
    desc = rng.standard_normal((5, DIM)).astype(np.float32)

    def fill(db):  # the same calls for both
        ids = db.add_descriptors(desc, np.arange(5.0), ["r"] * 5, sensor="Avia")
        again = db.add_descriptors(desc[:2], [0.0, 1.0], ["r", "r"])  # a retry: same ids
        top = db.query_descriptor(desc[3], k=2, exclude_recent_s=0.0)
        return ids, again, [(m.id, m.distance, m.sensor) for m in top], len(db)

    local = PlaceDatabase.open(tmp_path / "local.sqlite", method="solid")
    with PlaceDatabase.open(tmp_path / "served.sqlite", method="solid") as served:
        with serving(served, path) as url, PlaceDatabase.open(url, token=write) as client:
            assert fill(client) == fill(local)
            assert client.known_stamps() == local.known_stamps()
    local.close()


def test_each_place_records_the_token_robot_and_its_sensor(tmp_path, town, tokens):
    path, write, _ = tokens
    scan = town["Town01-Ouster"][0]
    with PlaceDatabase.open(tmp_path / "db.sqlite", method="solid") as db, serving(db, path) as url:
        with PlaceDatabase.open(url, token=write) as client:
            client.add(scan, 1.0, "Town01-Ouster", robot="someone-else", sensor="Ouster")
            match = client.query(scan, k=1)[0]
    assert (match.robot, match.sensor) == ("car1", "Ouster")


def _post(url, route, token, **kwargs):
    headers = {} if token is None else {"Authorization": f"Bearer {token}"}
    return httpx.post(url + route, headers=headers, timeout=30, **kwargs)


def _place(stamp_s: float = 99.0) -> dict:
    from helios_lpr.places.wire import Array

    array = Array.of(np.ones(DIM, np.float32)).model_dump()
    return {"sequence": "x", "stamp_s": stamp_s, "descriptor": array}


def test_requests_without_the_right_token_or_shape_are_refused_and_write_nothing(tmp_path, tokens):
    path, write, read = tokens
    rng = np.random.default_rng(1)
    with PlaceDatabase.open(tmp_path / "db.sqlite", method="solid") as db:
        db.add_descriptors(rng.standard_normal((3, DIM)), [0.0, 1.0, 2.0], ["a"] * 3)
        with serving(db, path, max_body_bytes=4096) as url:
            body = {"places": [_place()]}
            assert _post(url, "/v1/places", None, json=body).status_code == 401
            assert _post(url, "/v1/places", "forged" + write[6:], json=body).status_code == 401
            assert _post(url, "/v1/places", read, json=body).status_code == 403
            huge = {"places": [_place(float(i)) for i in range(40)]}
            assert _post(url, "/v1/places", write, json=huge).status_code == 413
            with_path = {"places": [{**_place(), "path": "/etc/passwd"}]}
            assert _post(url, "/v1/places", write, json=with_path).status_code == 422
            as_data = {
                "places": [{**_place(), "descriptor": {"shape": [16], "data": "/etc/passwd"}}]
            }
            assert _post(url, "/v1/places", write, json=as_data).status_code == 422
            assert httpx.get(url + "/v1/info", timeout=30).status_code == 401
            assert httpx.get(url + "/health", timeout=30).json()["places"] == 3
            with pytest.raises(PermissionError, match="401"):
                PlaceDatabase.open(url, token="not-a-token")
            with pytest.raises(PermissionError, match="401"):
                PlaceDatabase.open(url)
            with PlaceDatabase.open(url, token=read) as client, pytest.raises(PermissionError):
                client.add_descriptors(np.ones((1, DIM)), [5.0], ["a"])
            assert _post(url, "/v1/places", write, json=body).status_code == 200  # the control
        assert len(db) == 4 and db.known_stamps() == {
            ("a", 0.0),
            ("a", 1.0),
            ("a", 2.0),
            ("x", 99.0),
        }


def test_token_add_prints_the_token_once_and_stores_only_its_hash(tmp_path):
    path = tmp_path / "tokens.json"
    result = runner.invoke(app, ["token", "add", str(path), "--robot", "car1", "--scope", "write"])
    assert result.exit_code == 0, result.output
    token = result.stdout.strip().splitlines()[0]
    stored = path.read_text()
    assert len(token) >= 40 and token not in stored
    assert json.loads(stored)["tokens"][0]["robot"] == "car1"
    bad = runner.invoke(app, ["token", "add", str(path), "--robot", "car1", "--scope", "admin"])
    assert bad.exit_code == 2 and "scope 'admin'" in bad.output


def test_places_add_and_query_take_a_url(tmp_path, town, tokens):
    path, write, read = tokens
    folder, out = town["root"] / "Town02-Velodyne", tmp_path / "q.json"
    with PlaceDatabase.open(tmp_path / "db.sqlite", method="solid") as db, serving(db, path) as url:
        added = runner.invoke(
            app, ["places", "add", url, str(folder), "--token", write, "--no-progress"]
        )
        assert added.exit_code == 0 and "added 6 scans" in added.output, added.output
        asked = runner.invoke(
            app,
            [
                "places",
                "query",
                url,
                str(folder),
                "--json",
                str(out),
                "--token",
                read,
                "--exclude-recent-s",
                "0",
                "--no-progress",
            ],
        )
        assert asked.exit_code == 0, asked.output
        refused = runner.invoke(app, ["places", "query", url, str(folder), "--json", str(out)])
        assert refused.exit_code == 2 and "--token" in refused.output
    queries = json.loads(out.read_text())["queries"]
    assert len(queries) == 6
    assert {(m["robot"], m["sensor"]) for q in queries for m in q["matches"]} == {
        ("car1", "Velodyne")
    }


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _serve(db, tokens, port) -> subprocess.Popen:
    from helios_lpr.places.client import wait_until_serving

    code = "import sys; from helios_lpr.cli import main; sys.argv[0] = 'helios'; main()"
    args = ["serve", str(db), "--tokens", str(tokens), "--port", str(port), "--method", "solid"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-c", code, *args], env=env)
    try:
        assert wait_until_serving(f"http://127.0.0.1:{port}") >= 0  # /health answers 200
    except OSError:
        proc.kill()
        raise
    return proc


def test_kill_of_the_service_keeps_every_acknowledged_add_once(tmp_path, tokens):
    path, write, _ = tokens
    db, port = tmp_path / "db.sqlite", _free_port()
    desc = np.random.default_rng(2).standard_normal((60, DIM)).astype(np.float32)
    server = _serve(db, path, port)
    url = f"http://127.0.0.1:{port}"
    acknowledged = {}
    with PlaceDatabase.open(url, token=write) as client:
        for i in range(40):
            acknowledged[i] = client.add_descriptors(desc[i : i + 1], [float(i)], ["r"])[0]
    os.kill(server.pid, signal.SIGKILL)
    server.wait()
    server = _serve(db, path, port)
    try:
        with PlaceDatabase.open(url, token=write) as client:
            retried = client.add_descriptors(desc, np.arange(60.0), ["r"] * 60)
            assert retried[:40] == list(acknowledged.values()) and len(client) == 60
    finally:
        server.terminate()
        server.wait(timeout=30)


def test_serve_refuses_a_missing_token_file_or_database_before_listening(tmp_path, tokens):
    path, _, _ = tokens
    db = tmp_path / "none.sqlite"
    missing = runner.invoke(app, ["serve", str(db), "--tokens", str(tmp_path / "t.json")])
    assert missing.exit_code == 2 and "no token file" in missing.output
    no_db = runner.invoke(app, ["serve", str(db), "--tokens", str(path)])
    assert no_db.exit_code == 2 and "no such place database" in no_db.output
    assert not db.exists()


def test_the_service_speaks_tls_with_uvicorns_certificate_options(tmp_path, tokens, monkeypatch):
    openssl = shutil.which("openssl")
    if openssl is None:
        pytest.skip("openssl is not installed")
    path, write, _ = tokens
    key, cert = tmp_path / "key.pem", tmp_path / "cert.pem"
    subprocess.run(
        [openssl, "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", key, "-out", cert,
         "-days", "1", "-subj", "/CN=127.0.0.1", "-addext", "subjectAltName=IP:127.0.0.1"],
        check=True, capture_output=True,
    )  # fmt: skip
    port = _free_port()
    code = "import sys; from helios_lpr.cli import main; sys.argv[0] = 'helios'; main()"
    args = ["serve", tmp_path / "db.sqlite", "--tokens", path, "--port", port, "--method", "solid",
            "--ssl-keyfile", key, "--ssl-certfile", cert]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1", "SSL_CERT_FILE": str(cert)}
    proc = subprocess.Popen([sys.executable, "-c", code, *map(str, args)], env=env)
    monkeypatch.setenv("SSL_CERT_FILE", str(cert))  # the client trusts the test's certificate
    try:
        from helios_lpr.places.client import wait_until_serving

        url = f"https://127.0.0.1:{port}"
        assert wait_until_serving(url) == 0
        with pytest.raises(OSError):  # plain HTTP is not served
            PlaceDatabase.open(f"http://127.0.0.1:{port}", token=write)
        with PlaceDatabase.open(url, token=write) as client:
            assert client.add_descriptors(np.ones((1, DIM)), [0.0], ["a"]) == [1]
    finally:
        proc.terminate()
        proc.wait(timeout=30)
