"""The map page of `helios serve` in headless Chromium: trajectories, closures, robots, updates.

HELIOS_SCREENSHOT_DIR=docs/img keeps the screenshot (docs/img/places_map.png in docs/PLACES.md).
"""

from __future__ import annotations

import os
import re
import shutil

import numpy as np
import pytest

pytest.importorskip("fastapi")

from _browser import chromium, needs_chromium, png_size_and_colours  # noqa: E402
from _places_scenes import write_location  # noqa: E402
from _places_service import serving  # noqa: E402
from helios_lpr.io import load_scan, load_sequence  # noqa: E402
from helios_lpr.places import PlaceDatabase  # noqa: E402
from helios_lpr.places.tokens import add_token  # noqa: E402

pytestmark = needs_chromium()


def _drive(root, name):
    seq = load_sequence(root / name)
    scans = [load_scan(p, "benchmark") for p in seq.scan_paths]
    return scans, (seq.timestamps_ns - seq.timestamps_ns[0]) / 1e9, seq.poses


def _page(url: str, token: str, profile, *extra: str):
    args = ["--virtual-time-budget=8000", *extra, f"{url}/map#token={token}"]
    done = chromium(args, profile)
    assert done.returncode == 0, done.stderr[-2000:]
    return done


def test_the_map_page_shows_every_robot_its_places_and_the_closures(tmp_path):
    root = write_location(tmp_path / "town", 8)
    tokens = tmp_path / "tokens.json"
    car1, car2 = add_token(tokens, "car1", "write"), add_token(tokens, "car2", "write")
    viewer = add_token(tokens, "viewer", "read")
    ouster, velodyne = _drive(root, "Town01-Ouster"), _drive(root, "Town02-Velodyne")
    with (
        PlaceDatabase.open(tmp_path / "db.sqlite", method="solid") as db,
        serving(db, tokens) as url,
    ):
        with PlaceDatabase.open(url, token=car1) as client:
            for scan, stamp, pose in zip(*ouster, strict=True):
                client.add(scan, float(stamp), "Town01-Ouster", pose, sensor="Ouster")
        dom = _page(url, viewer, tmp_path / "p1", "--dump-dom").stdout
        assert len(re.findall(r'class="place"', dom)) == 8 and "car1 (Ouster)" in dom
        with PlaceDatabase.open(url, token=car2) as client:  # the other robot closes loops
            for scan, stamp, pose in zip(*velodyne, strict=True):
                client.query(scan, k=3, sequence="Town02-Velodyne", verify=True, pose=pose)
                client.add(scan, float(stamp), "Town02-Velodyne", pose, sensor="Velodyne")
        dom = _page(url, viewer, tmp_path / "p2", "--dump-dom").stdout  # the page follows adds
        shot = tmp_path / "places_map.png"
        _page(url, viewer, tmp_path / "p3", f"--screenshot={shot}", "--window-size=1200,700")
        denied = _page(url, "forged", tmp_path / "p4", "--dump-dom").stdout
    assert len(re.findall(r'class="place"', dom)) == 16
    assert len(re.findall(r'class="closure"', dom)) >= 4  # verified cross-robot matches
    assert "car2 (Velodyne)" in dom and "16 places, 8 recent queries" in dom
    assert "error 401" in denied and 'class="place"' not in denied
    (width, height), colours = png_size_and_colours(shot)
    assert (width, height) == (1200, 700) and colours > 16
    keep = os.environ.get("HELIOS_SCREENSHOT_DIR")
    if keep:
        shutil.copy(shot, os.path.join(keep, "places_map.png"))
    assert np.isfinite(velodyne[1]).all()
