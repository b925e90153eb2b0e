"""The HTML report renders in headless Chromium: the Table I table and the embedded plots show."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp

from _browser import chromium, needs_chromium, png_size_and_colours
from _evaluation_helpers import make_location
from helios_lpr.config import EvalConfig
from helios_lpr.evaluation import evaluate, write_report

SENSORS = ("Aeva", "Avia", "Ouster", "Velodyne")
pytestmark = needs_chromium()


def _result(noise: float, rng: np.random.Generator):
    """One place, 2 sessions x 4 sensors, 30 scans each on a loop of 15 spots (overlap 1 a spot)."""
    loc = make_location("Town", {f"Town{s:02d}-{x}": 30 for s in (1, 2) for x in SENSORS})
    for seq in loc.sequences:
        t = np.arange(len(seq)) * (2 * np.pi / 15)
        seq.positions_m = np.stack([60 * np.cos(t), 60 * np.sin(t)], axis=1)  # (N, 2)
    spots = np.concatenate([np.arange(len(seq)) % 15 for seq in loc.sequences])
    overlap = sp.csr_matrix((spots[:, None] == spots[None, :]).astype(np.float32))
    desc, start = {}, 0
    for seq in loc.sequences:
        own = spots[start : start + len(seq)]
        desc[seq.name] = np.eye(15)[own] * 3 + rng.normal(0, noise, (len(seq), 15))  # (N, 15)
        start += len(seq)
    return evaluate(desc, overlap, loc, EvalConfig(intra_min_database=5)), loc


@pytest.fixture(scope="module")
def report(tmp_path_factory) -> Path:
    rng = np.random.default_rng(0)
    out = tmp_path_factory.mktemp("report")
    good, loc = _result(0.3, rng)
    poor, _ = _result(2.0, rng)
    runtime = {"good": {"inference": {"median_ms": 12.0}, "retrieval_single": {"median_ms": 0.4},
                        "total_ms": 12.4, "database_size": 1600, "descriptor_dim": 15}}
    files = write_report({"good": good, "poor": poor}, out, location=loc, runtime=runtime,
                         title="browser test")
    return files["html"]


def test_report_dom_has_the_table_and_embedded_images(report, tmp_path):
    done = chromium(["--dump-dom", report.resolve().as_uri()], tmp_path / "profile")
    assert done.returncode == 0, done.stderr[-2000:]
    dom = done.stdout
    assert "<table" in dom and "Ouster" in dom and "Aeva" in dom
    assert re.search(r"<t[dh][^>]*>\s*good\s*</t[dh]>", dom), "method row missing from the table"
    sources = re.findall(r'<img[^>]*src="data:image/png;base64,([A-Za-z0-9+/=]+)"', dom)
    assert len(sources) >= 3  # recall, PR and the trajectory maps
    assert all(len(s) > 1000 for s in sources), "an embedded image is (nearly) empty"


def test_report_screenshot_is_a_non_blank_png(report, tmp_path):
    shot = tmp_path / "report.png"
    done = chromium([f"--screenshot={shot}", "--window-size=1400,2000", report.resolve().as_uri()],
                     tmp_path / "profile")
    assert done.returncode == 0 and shot.exists(), done.stderr[-2000:]
    (width, height), colours = png_size_and_colours(shot)
    assert (width, height) == (1400, 2000)
    assert colours > 16, "the screenshot is blank (a single colour)"
