"""Optional raw output: full-resolution frames in the HeLiPR raw record layouts (PROTOCOL.md 2).

Written under `<root>/raw/<Place><NN>/LiDAR/<Sensor>/<ns>.bin` (the HeLiPR sequence layout), so the
raw
readers (`io.load_records`, `io.load_scan`) are exercised on simulated data. Intensities are mapped
to
each sensor's own scale; Aeva radial velocities are the ego motion seen along each ray plus noise.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from helios_lpr.simulation.raycast import ScanResult

AEVA_VELOCITY_NOISE_M_S = 0.03  # SENSORS.md 1


def raw_records(
    name: str,
    result: ScanResult,
    velocity_sensor_m_s: np.ndarray,
    stamp_ns: int,
    rng: np.random.Generator,
) -> tuple[np.ndarray, str]:
    """Structured records of one frame and the `io.write_records` format name."""
    from helios_lpr.io.records import AEVA_LAST_25_BYTE_STAMP_NS, RECORD_DTYPES

    pts = result.points
    n = len(pts)
    intensity = pts[:, 3].astype(np.float64)
    t_ns = np.round(result.time_offset_s * 1e9).astype(np.int64)
    if name in ("Ouster", "Velodyne"):
        fmt = name.lower()
        rec = np.zeros(n, RECORD_DTYPES[fmt])
        rec["intensity"] = np.round(intensity * 255.0)
        rec["ring"] = result.channel
        if fmt == "ouster":
            rec["t"] = t_ns
            rec["reflectivity"] = np.round(intensity * 255.0)
        else:
            rec["time"] = result.time_offset_s
    elif name == "Avia":
        fmt = "avia"
        rec = np.zeros(n, RECORD_DTYPES[fmt])
        rec["reflectivity"] = np.round(intensity * 255.0)
        rec["tag"] = 0x10
        rec["line"] = result.channel
        rec["offset_time"] = t_ns
    elif name == "Aeva":
        fmt = "aeva29" if stamp_ns > AEVA_LAST_25_BYTE_STAMP_NS else "aeva25"
        rec = np.zeros(n, RECORD_DTYPES[fmt])
        xyz = pts[:, :3].astype(np.float64)
        unit = xyz / np.maximum(np.linalg.norm(xyz, axis=1, keepdims=True), 1e-9)
        # a static point approaches at the ego speed along the ray: v_r = -v . u
        rec["velocity"] = -(unit @ velocity_sensor_m_s) + rng.normal(0, AEVA_VELOCITY_NOISE_M_S, n)
        rec["reflectivity"] = intensity * 100.0
        rec["time_offset_ns"] = t_ns
        rec["line_index"] = result.channel
        if fmt == "aeva29":
            rec["intensity"] = -72.0 + 22.0 * intensity  # log-like, about -72 .. -50
    else:
        raise ValueError(f"no HeLiPR raw layout for sensor {name!r}")
    for axis, key in enumerate("xyz"):
        rec[key] = pts[:, axis]
    return rec, ("aeva" if fmt.startswith("aeva") else fmt)


def write_raw_frame(
    root: Path,
    sequence: str,
    name: str,
    stamp_ns: int,
    result: ScanResult,
    velocity_sensor_m_s: np.ndarray,
    rng: np.random.Generator,
) -> Path:
    from helios_lpr.io.records import write_records

    records, fmt = raw_records(name, result, velocity_sensor_m_s, stamp_ns, rng)
    return write_records(root / "raw" / sequence / "LiDAR" / name / f"{stamp_ns}.bin", records, fmt)
