"""A raw HeLiPR sequence (`<seq>/LiDAR/<Sensor>/<ns>.bin` + `LiDAR_GT/<Sensor>_gt.txt`, as
`helios simulate --raw` writes it) -> a ROS bag in the drivers' own layouts, with the ground truth
as `/tf` (`map` <- `<sensor>_frame` at every pose stamp).

`driver_records` re-packs raw records in a driver layout (`LAYOUTS`) so that decoding the bag
(`io.bags`) gives back the points, intensities and firing times of the raw reader exactly:
intensities are written at the raw scale (x 256 of the reader's [0, 1]), times in each driver's
unit and reference (relative ns, relative s, absolute ns or s).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

_F4, _F8, _U4, _I4, _U2, _U1 = "<f4", "<f8", "<u4", "<i4", "<u2", "u1"


def _packed(fields: list[tuple[str, str, int]], step: int) -> np.dtype:
    names, formats, offsets = zip(*fields, strict=True)
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": step})


# layout -> PointCloud2 point dtype (offsets as the drivers publish them)
LAYOUTS: dict[str, np.dtype] = {
    "ouster": _packed(
        [("x", _F4, 0), ("y", _F4, 4), ("z", _F4, 8), ("intensity", _F4, 16), ("t", _U4, 20),
         ("reflectivity", _U2, 24), ("ring", _U2, 26), ("ambient", _U2, 28), ("range", _U4, 32)],
        48,
    ),
    "ouster-native": _packed(
        [("x", _F4, 0), ("y", _F4, 4), ("z", _F4, 8), ("t", _U4, 16), ("range", _U4, 20),
         ("signal", _U2, 24), ("reflectivity", _U2, 26), ("near_ir", _U2, 28), ("ring", _U2, 30)],
        32,
    ),
    "velodyne": _packed(
        [("x", _F4, 0), ("y", _F4, 4), ("z", _F4, 8), ("intensity", _F4, 12), ("ring", _U2, 16),
         ("time", _F4, 18)],
        22,
    ),
    "livox2": _packed(
        [("x", _F4, 0), ("y", _F4, 4), ("z", _F4, 8), ("intensity", _F4, 12), ("tag", _U1, 16),
         ("line", _U1, 17), ("timestamp", _F8, 18)],
        26,
    ),
    "aeva": _packed(
        [("x", _F4, 0), ("y", _F4, 4), ("z", _F4, 8), ("reflectivity", _F4, 12),
         ("velocity", _F4, 16), ("time_offset_ns", _I4, 20), ("line_index", _U1, 24),
         ("intensity", _F4, 25)],
        29,
    ),
    "hesai": _packed(
        [("x", _F4, 0), ("y", _F4, 4), ("z", _F4, 8), ("intensity", _F4, 16),
         ("timestamp", _F8, 24), ("ring", _U2, 32)],
        48,
    ),
    "robosense": _packed(
        [("x", _F4, 0), ("y", _F4, 4), ("z", _F4, 8), ("intensity", _F4, 16), ("ring", _U2, 20),
         ("timestamp", _F8, 24)],
        32,
    ),
    "nebula": _packed(
        [("x", _F4, 0), ("y", _F4, 4), ("z", _F4, 8), ("intensity", _U1, 12),
         ("return_type", _U1, 13), ("channel", _U2, 14), ("azimuth", _F4, 16),
         ("elevation", _F4, 20), ("distance", _F4, 24), ("time_stamp", _U4, 28)],
        32,
    ),
}  # fmt: skip
LIVOX_CUSTOM = "livox-custom"
# the layout each HeLiPR sensor is published in by default
DEFAULT_LAYOUTS = {"Ouster": "ouster", "Velodyne": "velodyne", "Avia": LIVOX_CUSTOM, "Aeva": "aeva"}


def random_raw_records(fmt: str, n: int, rng: np.random.Generator) -> np.ndarray:
    """Raw HeLiPR records of layout `fmt` for tests and benchmarks: x, y, z within 40 m, integer
    intensities 0-255, firing times within one 100 ms sweep, channels 0-5 (Aeva: velocity and the
    dB-like intensity too)."""
    from helios_lpr.io.records import RECORD_DTYPES, TIME_FIELDS

    rec = np.zeros(n, RECORD_DTYPES[fmt])
    for axis in "xyz":
        rec[axis] = rng.uniform(-40, 40, n)
    field, scale = TIME_FIELDS[fmt]
    times = rng.uniform(0.0, 0.1, n) / scale
    rec[field] = np.round(times) if rec[field].dtype.kind in "iu" else times
    for name in ("intensity", "reflectivity"):
        if name in rec.dtype.names and not (fmt.startswith("aeva") and name == "intensity"):
            rec[name] = rng.integers(0, 256, n)
    for name in ("ring", "line", "line_index"):
        if name in rec.dtype.names:
            rec[name] = rng.integers(0, 6, n)
    if fmt.startswith("aeva"):
        rec["velocity"] = rng.normal(0, 1, n)
        rec["intensity"] = rng.uniform(-70, -50, n)
    return rec


def _common(records: np.ndarray, fmt: str) -> dict[str, np.ndarray]:
    """xyz, raw-scale intensity, firing times (ns after the stamp) and channel of raw records."""
    from helios_lpr.io.records import TIME_FIELDS
    from helios_lpr.io.scans import records_to_points

    points = records_to_points(records, fmt)  # (N, 4), intensity in [0, 1]
    field, scale = TIME_FIELDS[fmt]
    times_ns = np.round(records[field].astype(np.float64) * scale * 1e9).astype(np.int64)
    names = records.dtype.names
    channel_field = next(f for f in ("ring", "line", "line_index") if f in names)
    return {
        "xyz": points[:, :3],
        "intensity": points[:, 3] * np.float32(256.0),
        "times_ns": times_ns,
        "times_s": records[field].astype(np.float64) * scale,
        "channel": records[channel_field].astype(np.int64),
        "records": records,
    }


def driver_records(records: np.ndarray, fmt: str, layout: str, stamp_ns: int) -> np.ndarray:
    """Raw records of HeLiPR layout `fmt` (ouster, velodyne, avia, aeva25, aeva29) -> records of
    driver `layout` (a key of LAYOUTS, or `livox-custom` for the CustomMsg point dtype, whose
    offset_time then counts from the first point: `timebase = stamp + min offset`)."""
    from helios_lpr.io.pointcloud2 import LIVOX_POINT_DTYPE

    c = _common(records, fmt)
    n = len(records)
    if layout == LIVOX_CUSTOM:
        out = np.zeros(n, LIVOX_POINT_DTYPE)
        out["offset_time"] = c["times_ns"] - (c["times_ns"].min() if n else 0)
        out["reflectivity"] = np.round(c["intensity"])
        out["tag"] = 0x10
        out["line"] = c["channel"]
    else:
        out = np.zeros(n, LAYOUTS[layout])
        _fill(out, layout, c, stamp_ns)
    for axis, name in enumerate("xyz"):
        out[name] = c["xyz"][:, axis]
    return out


def _fill(out: np.ndarray, layout: str, c: dict, stamp_ns: int) -> None:
    names = out.dtype.names
    for name in ("intensity", "signal", "reflectivity"):
        if name in names and not (layout == "aeva" and name == "intensity"):
            out[name] = np.round(c["intensity"]) if out[name].dtype.kind != "f" else c["intensity"]
    for name in ("ring", "line", "line_index", "channel"):
        if name in names:
            out[name] = c["channel"]
    if layout in ("ouster", "ouster-native"):
        out["t"] = c["times_ns"]
    elif layout == "velodyne":
        out["time"] = c["times_s"]
    elif layout == "livox2":
        out["tag"] = 0x10
        out["timestamp"] = (int(stamp_ns) + c["times_ns"]).astype(np.float64)  # absolute ns
    elif layout == "aeva":
        raw = c["records"]
        out["velocity"] = raw["velocity"] if "velocity" in raw.dtype.names else 0.0
        out["time_offset_ns"] = c["times_ns"]
        out["intensity"] = raw["intensity"] if "intensity" in raw.dtype.names else 0.0
    elif layout in ("hesai", "robosense"):
        out["timestamp"] = int(stamp_ns) * 1e-9 + c["times_s"]  # absolute seconds
    elif layout == "nebula":
        out["time_stamp"] = c["times_ns"]


def write_raw_sequence_bag(
    sequence: str | Path,
    out: str | Path,
    storage: str,
    layouts: dict[str, str] | None = None,
    sensors: tuple[str, ...] | None = None,
    tf: bool = True,
) -> Path:
    """Write a raw HeLiPR sequence folder as one bag: topic `/<sensor>/points` per sensor in its
    layout (`DEFAULT_LAYOUTS` unless `layouts` says otherwise), `/tf` from the ground truth
    (`tf=False`: no poses in the bag, as a robot without localisation records it)."""
    return write_raw_sessions_bag([sequence], out, storage, layouts, sensors, tf)


def write_raw_sessions_bag(
    sequences: Sequence[str | Path],
    out: str | Path,
    storage: str,
    layouts: dict[str, str] | None = None,
    sensors: tuple[str, ...] | None = None,
    tf: bool = True,
) -> Path:
    """Write several raw sessions (e.g. `Town01`, `Town02` of `simulate --raw`) one after another
    into ONE bag, as a robot that records a multi-session day in one file: the same topics and
    frames for every session, the ground truth of all of them on one `/tf` (they share the world
    frame). The sessions must follow each other in time (each starts after the previous one's last
    stamp; the simulator's sessions are a day apart); ValueError naming the session otherwise."""
    from helios_lpr.io.bag_writer import BagWriter
    from helios_lpr.io.records import load_records

    layouts = {**DEFAULT_LAYOUTS, **(layouts or {})}
    if not sequences:
        raise ValueError(f"{out}: no sessions to write")
    events: list[tuple[int, int, str, tuple]] = []  # (stamp, order, kind, payload): in time order
    previous_end, previous = None, None
    for sequence in map(Path, sequences):
        session = _session_events(sequence, sensors, tf)
        if not session:
            raise ValueError(f"{sequence}: no LiDAR scans")
        first, last = min(e[0] for e in session), max(e[0] for e in session)
        if previous_end is not None and first <= previous_end:
            raise ValueError(
                f"{sequence}: starts at {first} ns, before {previous} ends ({previous_end} ns); "
                "sessions of one bag must follow each other in time"
            )
        previous_end, previous = last, sequence
        events.extend(session)
    with BagWriter(out, storage) as bag:
        for stamp, _, kind, payload in sorted(events, key=lambda e: (e[0], e[1])):
            if kind == "tf":
                bag.tf(stamp, "map", payload[0], payload[1])
                continue
            name, frame, path, fmt = payload
            records = load_records(path, fmt)  # one scan in memory at a time
            _write_cloud(bag, f"/{name.lower()}/points", stamp, frame, records, fmt, layouts[name])
    return Path(out)


def _session_events(
    sequence: Path, sensors: tuple[str, ...] | None, tf: bool
) -> list[tuple[int, int, str, tuple]]:
    """Ground-truth poses (when `tf`) and scan files of one raw sequence as bag events; the scans
    are read when written (one in memory at a time)."""
    from helios_lpr.io.poses import load_helipr_gt
    from helios_lpr.io.records import name_stamp_ns, resolve_format

    events = []
    for folder in sorted(p for p in (sequence / "LiDAR").iterdir() if p.is_dir()):
        name = folder.name
        if sensors is not None and name not in sensors:
            continue
        frame = f"{name.lower()}_frame"
        if tf:
            gt_stamps, gt_poses = load_helipr_gt(sequence / "LiDAR_GT" / f"{name}_gt.txt")
            for stamp, pose in zip(gt_stamps, gt_poses, strict=True):
                events.append((int(stamp), 0, "tf", (frame, pose)))
        for path in sorted(folder.glob("*.bin")):
            fmt = resolve_format(path, name.lower())  # concrete: aeva25 or aeva29 for Aeva
            events.append((name_stamp_ns(path), 1, "cloud", (name, frame, path, fmt)))
    return events


def _write_cloud(bag, topic: str, stamp: int, frame: str, records, fmt: str, layout: str) -> None:
    packed = driver_records(records, fmt, layout, stamp)
    if layout == LIVOX_CUSTOM:
        first = int(_common(records, fmt)["times_ns"].min()) if len(records) else 0
        bag.livox_custom(topic, stamp, frame, stamp + first, packed)
    else:
        bag.pointcloud2(topic, stamp, frame, packed)
