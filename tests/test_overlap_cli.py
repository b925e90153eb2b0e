"""`helios overlap` and `helios mine` end to end on a small synthetic split."""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from helios_lpr.cli import app
from helios_lpr.overlap import PairIndex, load_overlap, overlap_matrix
from helios_lpr.overlap.synthetic import write_synthetic_place

runner = CliRunner()


@pytest.fixture(scope="module")
def split(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli")
    write_synthetic_place(
        root, "Town", 4, np.random.default_rng(1), sensors=("Aeva", "Ouster"), spacing_m=40.0
    )
    return root


def run(*args: str):
    result = runner.invoke(app, [str(a) for a in args])
    return result


def test_overlap_command_writes_matrix_and_row_plot(split, tmp_path):
    out = split / "overlap_Town.npz"
    png = tmp_path / "row.png"
    result = run(
        "overlap",
        split,
        "--place",
        "Town",
        "--out",
        out,
        "--workers",
        "1",
        "--plot-row",
        "2",
        "--plot",
        png,
    )
    assert result.exit_code == 0, result.output
    assert "Town: 8 scans in 2 folders" in result.output
    om = load_overlap(out)
    from helios_lpr.io import load_location

    ref = overlap_matrix(load_location(split, "Town"), workers=1, progress=False)
    np.testing.assert_array_equal(om.matrix.toarray(), ref.matrix.toarray())
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


def test_overlap_shards_merge_and_text_export(split, tmp_path):
    for i in range(2):
        result = run(
            "overlap",
            split,
            "--place",
            "Town",
            "--shard",
            f"{i}/2",
            "--out",
            tmp_path / f"s{i}.npz",
        )
        assert result.exit_code == 0, result.output
    result = run(
        "overlap",
        split,
        "--place",
        "Town",
        "--merge",
        tmp_path / "s0.npz",
        "--merge",
        tmp_path / "s1.npz",
        "--out",
        tmp_path / "all.txt",
    )
    assert result.exit_code == 0, result.output
    lines = (tmp_path / "all.txt").read_text().splitlines()
    assert len(lines) == 8 and all(len(line.split()) == 8 for line in lines)
    result = run(
        "overlap",
        split,
        "--place",
        "Town",
        "--input",
        tmp_path / "all.txt",
        "--out",
        tmp_path / "back.npz",
    )
    assert result.exit_code == 0, result.output


def test_mine_command_both_kinds(split, tmp_path):
    assert (
        run("overlap", split, "--place", "Town", "--out", split / "overlap_Town.npz").exit_code == 0
    )
    result = run("mine", split, "--out", tmp_path / "tuples.npz")
    assert result.exit_code == 0, result.output
    assert "overlap tuples: 8 scans" in result.output
    index = PairIndex.load(tmp_path / "tuples.npz")
    assert index.kind == "overlap" and len(index) == 8 and index.has_positive.any()
    result = run(
        "mine", split, "--distance", "--d-pos", "10", "--d-neg", "50", "--out", tmp_path / "d.npz"
    )
    assert result.exit_code == 0, result.output
    assert PairIndex.load(tmp_path / "d.npz").kind == "distance"


def test_cli_errors_are_clean(split, tmp_path):
    result = run("overlap", split, "--place", "Nowhere", "--out", tmp_path / "x.npz")
    assert result.exit_code == 2 and "no <Nowhere>" in result.output
    result = run("overlap", split, "--place", "Town", "--out", tmp_path / "x.npz", "--shard", "3/2")
    assert result.exit_code == 2 and "shard" in result.output
    result = run("overlap", split, "--place", "Town", "--plot-row", "1")
    assert result.exit_code == 2 and "--plot" in result.output
    result = run("mine", tmp_path, "--out", tmp_path / "t.npz", "--d-pos", "3")
    assert result.exit_code == 2
