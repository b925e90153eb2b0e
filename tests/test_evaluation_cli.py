"""`helios evaluate` end to end on a small dataset root written in the test."""

from __future__ import annotations

import json

import numpy as np
import pytest
import scipy.sparse as sp
from typer.testing import CliRunner

from helios_lpr.cli import app
from helios_lpr.evaluation.pickles import write_benchmark_pickles
from helios_lpr.io import load_location
from helios_lpr.io.benchmark import write_sequence
from helios_lpr.overlap import OverlapMatrix, save_overlap

SENSORS = ("Aeva", "Avia", "Ouster", "Velodyne")
N_SCANS = 36


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """Town01/02 x 4 sensors, 36 scans 10 s apart on a loop of 12 places (scans: random points)."""
    rng = np.random.default_rng(0)
    root = tmp_path_factory.mktemp("town")
    places = np.arange(N_SCANS) % 12
    for session in (1, 2):
        for sensor in SENSORS:
            stamps = session * 10**13 + np.arange(N_SCANS, dtype=np.int64) * 10**10
            angle = places * (2 * np.pi / 12)
            xy = np.stack([100 * np.cos(angle), 100 * np.sin(angle)], axis=1)
            scans = [
                np.hstack([rng.uniform(-0.5, 0.5, (8192, 3)), rng.random((8192, 1))]).astype(
                    np.float32
                )
                for _ in range(N_SCANS)
            ]
            write_sequence(root / f"Town{session:02d}-{sensor}", stamps, scans, xy)
    location = load_location(root, "Town")
    pos = np.concatenate([places for _ in location.sequences])
    dense = (pos[:, None] == pos[None, :]).astype(np.float32) * 0.9  # same place: overlap 0.9
    om = OverlapMatrix(sp.csr_matrix(dense), location.names, [N_SCANS] * len(location.names))
    save_overlap(root / "overlap_Town.npz", om)
    desc = {
        s.name: (np.eye(12)[places] * 5 + rng.normal(0, 1.0, (N_SCANS, 12))).astype(np.float32)
        for s in location.sequences
    }
    np.savez(root.parent / "desc.npz", **desc)
    return root, root.parent / "desc.npz", location, om, desc


def _run(*args):
    result = CliRunner().invoke(app, [str(a) for a in args])
    return result


def test_evaluate_descriptors_writes_the_json_schema_and_report(dataset, tmp_path):
    root, desc_file, *_ = dataset
    out = tmp_path / "out.json"
    result = _run(
        "evaluate", root, "--place", "Town", "--overlap", root / "overlap_Town.npz",
        "--descriptors", desc_file, "--json", out, "--report", tmp_path / "report",
        "--set", "eval.intra_min_database=5",
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    data = json.loads(out.read_text())
    assert set(data) == {"pairs", "table"}
    assert len(data["pairs"]) == 2 * 8
    assert all(set(p) == {"database", "query", "recall"} for p in data["pairs"])
    assert all(len(p["recall"]) == 30 and 0 <= min(p["recall"]) for p in data["pairs"])
    assert set(data["table"]) == {"Ouster", "Aeva"}
    assert set(data["table"]["Aeva"]) == {"Narrow", "Wide"}
    intra = next(p for p in data["pairs"] if p["database"] == p["query"] == "Town01-Ouster")
    assert intra["recall"] is not None  # 36 scans over 350 s, revisits every 120 s
    for name in ("metrics.json", "table.md", "recall.png", "pr.png", "report.html"):
        assert (tmp_path / "report" / name).is_file()
    html = (tmp_path / "report" / "report.html").read_text()
    assert "data:image/png;base64," in html and "Town N" in html
    assert "| Ouster | desc |" in result.output  # the Table I layout printed


def test_evaluate_default_overlap_path_and_pairs(dataset, tmp_path):
    root, desc_file, *_ = dataset
    out = tmp_path / "pair.json"
    result = _run("evaluate", root, "--place", "Town", "--descriptors", desc_file, "--json", out,
                  "--pair", "Town01-Aeva:Town02-Aeva")  # fmt: skip
    assert result.exit_code == 0, result.output
    data = json.loads(out.read_text())
    assert [(p["database"], p["query"]) for p in data["pairs"]] == [("Town01-Aeva", "Town02-Aeva")]


def test_evaluate_benchmark_pickles(dataset, tmp_path):
    root, desc_file, location, om, desc = dataset
    db, q = write_benchmark_pickles(location, om, ["Town01-Ouster", "Town01-Aeva"],
                                    ["Town01-Avia", "Town02-Velodyne"], tmp_path)  # fmt: skip
    out = tmp_path / "pk.json"
    result = _run("evaluate", tmp_path, "--db-pickle", db, "--query-pickle", q,
                  "--descriptors", desc_file, "--json", out)  # fmt: skip
    assert result.exit_code == 0, result.output
    data = json.loads(out.read_text())
    assert len(data["pairs"]) == 4
    # Same numbers as evaluating with the full overlap matrix.
    from helios_lpr.evaluation import evaluate

    ref = evaluate(desc, om, location, pairs=[(p["database"], p["query"]) for p in data["pairs"]])
    assert [p.recall for p in ref.pairs] == [p["recall"] for p in data["pairs"]]


def test_evaluate_handcrafted_method_on_scans(dataset, tmp_path):
    root, *_ = dataset
    out = tmp_path / "sc.json"
    result = _run("evaluate", root, "--place", "Town", "--method", "solid", "--json", out,
                  "--pair", "Town01-Ouster:Town02-Velodyne", "--runtime",
                  "--save-descriptors", tmp_path / "solid.npz")  # fmt: skip
    assert result.exit_code == 0, result.output
    data = json.loads(out.read_text())
    assert len(data["pairs"]) == 1 and len(data["pairs"][0]["recall"]) == 30
    saved = np.load(tmp_path / "solid.npz")
    assert saved["Town01-Ouster"].shape[0] == N_SCANS
    assert "runtime per scan" in result.output


def test_evaluate_bad_input_exits_with_a_message(dataset, tmp_path):
    root, desc_file, location, om, desc = dataset
    bad = dict(desc)
    bad["Town02-Avia"] = bad["Town02-Avia"][:-1]
    np.savez(tmp_path / "bad.npz", **bad)
    result = _run("evaluate", root, "--place", "Town", "--descriptors", tmp_path / "bad.npz")
    assert result.exit_code == 2
    assert "Town02-Avia: 35 rows but the folder has 36 scans" in result.output
    result = _run("evaluate", root, "--place", "Town")
    assert result.exit_code == 2 and "exactly one of" in result.output
    result = _run("evaluate", root, "--place", "Town", "--descriptors", desc_file,
                  "--overlap", tmp_path / "missing.npz")  # fmt: skip
    assert result.exit_code == 2 and "not found" in result.output
    result = _run("evaluate", root, "--place", "Town", "--method", "nope")
    assert result.exit_code == 2 and "unknown --method" in result.output


class _MeanModel:
    """Stand-in for a checkpoint's model: descriptor = mean and spread of the (/100) points."""

    descriptor_dim = 6
    training = False

    def parameters(self):
        import torch

        yield torch.zeros(1)

    def eval(self):
        return self

    def train(self, mode=True):
        return self

    def __call__(self, batch):
        import torch

        return torch.stack([torch.cat([p.mean(0), p.std(0)]) for p in batch])


def test_evaluate_checkpoint_path_uses_load_model_and_describe(dataset, tmp_path, monkeypatch):
    import helios_lpr.model.checkpoint as checkpoint

    root, *_ = dataset
    run = tmp_path / "run"
    run.mkdir()
    (run / "best.safetensors").write_bytes(b"")
    loaded = []
    monkeypatch.setattr(
        checkpoint, "load_model", lambda path, **kw: loaded.append(path) or _MeanModel()
    )
    out = tmp_path / "ck.json"
    result = _run("evaluate", root, "--place", "Town", "--checkpoint", run, "--json", out,
                  "--pair", "Town01-Ouster:Town02-Aeva")  # fmt: skip
    assert result.exit_code == 0, result.output
    assert loaded == [run / "best.safetensors"]
    assert len(json.loads(out.read_text())["pairs"][0]["recall"]) == 30
    assert "| run |" in result.output  # the table row is named by the run folder, not "best"


def test_evaluate_cache_resumes_a_stopped_run_and_refuses_another_checkpoint(
    dataset, tmp_path, monkeypatch
):
    import helios_lpr.model.checkpoint as checkpoint

    root, *_ = dataset
    run, cache = tmp_path / "run", tmp_path / "cache"
    run.mkdir()
    (run / "best.safetensors").write_bytes(b"weights A")
    described = []

    class Counting(_MeanModel):
        def __call__(self, batch):
            described.append(len(batch))
            return super().__call__(batch)

    monkeypatch.setattr(checkpoint, "load_model", lambda path, **kw: Counting())
    args = ["evaluate", root, "--place", "Town", "--checkpoint", run,
            "--pair", "Town01-Ouster:Town02-Aeva"]  # fmt: skip
    assert _run(*args, "--json", tmp_path / "plain.json").exit_code == 0
    first = _run(*args, "--cache", cache, "--json", tmp_path / "cached.json")
    assert first.exit_code == 0, first.output
    assert sorted(p.name for p in cache.iterdir()) == [
        "Town01-Ouster.npz", "Town02-Aeva.npz", "source.txt"
    ]  # fmt: skip
    plain = json.loads((tmp_path / "plain.json").read_text())
    assert json.loads((tmp_path / "cached.json").read_text()) == plain

    (cache / "Town02-Aeva.npz").unlink()  # as if stopped before the second folder was done
    described.clear()
    resumed = _run(*args, "--cache", cache, "--json", tmp_path / "resumed.json")
    assert resumed.exit_code == 0, resumed.output
    assert sum(described) == N_SCANS  # only the missing folder was described again
    assert json.loads((tmp_path / "resumed.json").read_text()) == plain

    (run / "best.safetensors").write_bytes(b"weights B")
    other = _run(*args, "--cache", cache)
    assert other.exit_code == 2 and "descriptor cache of another source" in other.output


def test_evaluate_cache_describes_a_folder_again_when_its_files_changed(dataset, tmp_path):
    import shutil

    root, *_ = dataset
    cache, other = tmp_path / "cache", tmp_path / "other"

    def evaluate(data, *extra):
        return _run("evaluate", data, "--place", "Town", "--method", "solid",
                    "--pair", "Town01-Ouster:Town02-Velodyne", *extra)  # fmt: skip

    def cached(name):
        with np.load(cache / f"{name}.npz") as f:
            return f["descriptors"]

    assert evaluate(root, "--cache", cache).exit_code == 0
    first = cached("Town01-Ouster")
    # Another dataset with the same folder names and scan counts (issue 22: the cache returned
    # the first dataset's descriptors): the changed folder is described again.
    shutil.copytree(root, other)
    for scan in sorted((other / "Town01-Ouster" / "LiDAR").glob("*.bin")):
        points = np.fromfile(scan, "<f4").reshape(-1, 4)
        points[:, :3] = points[::-1, :3] * 2.0
        points.tofile(scan)
    plain = evaluate(other, "--json", tmp_path / "plain.json")
    again = evaluate(other, "--cache", cache, "--json", tmp_path / "cached.json")
    assert plain.exit_code == 0 and again.exit_code == 0, again.output
    assert not np.array_equal(cached("Town01-Ouster"), first)
    assert (tmp_path / "plain.json").read_text() == (tmp_path / "cached.json").read_text()


@pytest.mark.slow
def test_evaluate_real_checkpoint(tmp_path):
    from helios_lpr.config import HeliosConfig
    from helios_lpr.model import build_model
    from helios_lpr.training.checkpoint import save_checkpoint

    rng = np.random.default_rng(0)
    root = tmp_path / "data"
    for sensor in ("Aeva", "Ouster"):
        stamps = 10**13 + np.arange(4, dtype=np.int64) * 10**10
        scans = [
            np.hstack([rng.uniform(-0.5, 0.5, (8192, 3)), rng.random((8192, 1))]).astype(np.float32)
            for _ in range(4)
        ]
        write_sequence(root / f"Town01-{sensor}", stamps, scans, np.zeros((4, 2)))
    location = load_location(root, "Town")
    om = OverlapMatrix(sp.identity(8, format="csr", dtype=np.float32), location.names, [4, 4])
    save_overlap(root / "overlap_Town.npz", om)
    config = HeliosConfig()
    config.model.name = "minkloc3dv2"
    save_checkpoint(tmp_path / "m.safetensors", build_model("minkloc3dv2"), config)
    result = _run("evaluate", root, "--place", "Town", "--checkpoint", tmp_path / "m.safetensors",
                  "--pair", "Town01-Ouster:Town01-Aeva", "--json", tmp_path / "o.json")  # fmt: skip
    assert result.exit_code == 0, result.output
    assert json.loads((tmp_path / "o.json").read_text())["pairs"][0]["recall"] is None


def test_evaluate_reads_the_benchmark_text_overlap(dataset, tmp_path):
    from helios_lpr.overlap import export_text

    root, desc_file, location, om, desc = dataset
    text = export_text(om, tmp_path / "overlap_matrix_validation_Town.txt")
    out_txt, out_npz = tmp_path / "t.json", tmp_path / "n.json"
    for overlap, out in ((text, out_txt), (root / "overlap_Town.npz", out_npz)):
        result = _run("evaluate", root, "--place", "Town", "--overlap", overlap,
                      "--descriptors", desc_file, "--json", out)  # fmt: skip
        assert result.exit_code == 0, result.output
    assert json.loads(out_txt.read_text()) == json.loads(out_npz.read_text())
