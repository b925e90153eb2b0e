"""Simulated frames against the real samples in ../shared/data/real (skipped when absent)."""

from __future__ import annotations

import numpy as np
import pytest

from helios_lpr.sensors import get_sensor, mounting_pose
from helios_lpr.simulation.raycast import scan_full
from helios_lpr.simulation.realism import (
    angular_coverage,
    centre_edge_density,
    histogram_intersection,
    range_histogram,
)

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def frames():
    """Four keyframes of a simulated town: {sensor: [points (N, 4)]}."""
    from helios_lpr.simulation.dataset import plan_place, stream
    from helios_lpr.simulation.presets import PlaceSpec
    from helios_lpr.simulation.session import make_session

    plan = plan_place(PlaceSpec("test", "Real", "town", 1, 200.0, 220.0), 0, seed=0)
    session = make_session(
        plan.world, 0, stream(0, 0, "session", 0), plan.routes[0].positions_m[:, :2]
    )
    keys = plan.keyframes[0][np.linspace(0, len(plan.keyframes[0]) - 1, 4).astype(int)]
    out = {}
    for name in ("Avia", "Aeva", "Ouster", "HDL64"):
        out[name] = [
            scan_full(
                [session.scene],
                get_sensor(name),
                plan.routes[0].poses[f] @ mounting_pose(name),
                np.random.default_rng(k),
            ).points
            for k, f in enumerate(keys)
        ]
    return out


def _hist(clouds):
    return np.mean([range_histogram(c) for c in clouds], axis=0)


def test_ouster_range_histogram_is_shaped_like_the_real_frame(real_file, frames):
    from helios_lpr.io import load_ouster_pcap

    real = load_ouster_pcap(
        real_file("ouster/OS-2-128-U1_v2.3.0_1024x10.pcap"),
        real_file("ouster/OS-2-128-U1_v2.3.0_1024x10.json"),
    )
    assert histogram_intersection(_hist([real]), _hist(frames["Ouster"])) > 0.6
    assert np.mean([len(f) for f in frames["Ouster"]]) == pytest.approx(len(real), rel=0.2)


def test_hdl64_range_histogram_is_shaped_like_the_kitti_scan(real_file, frames):
    from helios_lpr.io import load_scan

    real = load_scan(real_file("kitti/hdl64_000000.bin"), "kitti")
    assert histogram_intersection(_hist([real]), _hist(frames["HDL64"])) > 0.65
    assert np.mean([len(f) for f in frames["HDL64"]]) == pytest.approx(len(real), rel=0.2)


def test_aeva_returns_and_ranges_are_like_the_real_frames(real_file, frames):
    from helios_lpr.io import load_scan

    real = [load_scan(real_file(f"helipr_aeva/00000{i}.bin"), "aeva") for i in (0, 1)]
    assert histogram_intersection(_hist(real), _hist(frames["Aeva"])) > 0.55
    assert np.mean([len(f) for f in frames["Aeva"]]) == pytest.approx(
        np.mean([len(r) for r in real]), rel=0.2
    )


def test_avia_coverage_is_like_the_real_frames(real_file, frames):
    from helios_lpr.io import load_scan

    real = [load_scan(real_file(f"helipr_avia/00000{i}.bin"), "avia") for i in (0, 1)]
    for cell in (0.5, 1.0):
        cov_real = np.mean([angular_coverage(r, cell) for r in real])
        cov_sim = np.mean([angular_coverage(f, cell) for f in frames["Avia"]])
        assert cov_sim == pytest.approx(cov_real, rel=0.3)
    # denser at the centre than at the edge in both (the real frames lose more far/sky returns
    # there)
    assert np.mean([centre_edge_density(r) for r in real]) > 1.0
    assert np.mean([centre_edge_density(f) for f in frames["Avia"]]) > 1.0
    assert histogram_intersection(_hist(real), _hist(frames["Avia"])) > 0.6
