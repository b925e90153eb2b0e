"""Raw dataset layouts -> `RawSource`s: one sensor of one drive, its scans and its trajectory.

- HeLiPR: scans `<seq>/LiDAR/<Sensor>/<ns>.bin`, ground truth `<seq>/LiDAR_GT/<Sensor>_gt.txt`
  (sensor poses), output `<seq>-<Sensor>`;
- MulRan: scans `<seq>/sensor_data/Ouster/<ns>.bin` (or `<seq>/Ouster/`), poses
  `<seq>/global_pose.csv` (base frame), output `<seq>-OS1`;
- NCLT: scans `<date>/velodyne_sync/<utime_us>.bin`, ground truth `groundtruth_<date>.csv` (body)
  in `<date>/` or next to it, output `NCLT<NN>-HDL32`.

(PROTOCOL.md 2 and 3.) MulRan and NCLT poses are turned into sensor poses with the extrinsics of
PROTOCOL.md 3; their records carry no firing times, so those scans are not undistorted. NCLT dates
are numbered in sorted order (`NCLT01` = the earliest); the date is kept in each folder's
`prepare.json`, and dates prepared earlier into the same root keep their numbers (new dates come
after them, so a date prepared later may get a higher number than a later date). RAW may be one
sequence folder or a folder of sequence folders.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from helios_lpr.preparation.undistort import Trajectory

DATASETS = ("helipr", "mulran", "nclt")
# MulRan Ouster -> base (PROTOCOL.md 3): translation (m) and yaw (deg), mounted backwards
MULRAN_OUSTER_IN_BASE = ((1.7042, -0.021, 1.8047), (0.0, 0.0, 179.67))
# NCLT Velodyne -> body: translation (m) and roll, pitch, yaw (deg)
NCLT_VELODYNE_IN_BODY = ((0.002, -0.004, -0.957), (0.807, 0.166, -90.703))


@dataclass
class RawSource:
    """One sensor of one raw drive.

    folder_name: the output `<Place><NN>-<Sensor>`; fmt: the `load_records` format; timestamps_ns:
    (N,) int64, sorted, one per scan path; trajectory: sensor -> world poses; timed: the records
    carry per-point firing times (undistortion possible); livox: apply the toolbox FOV crop.
    """

    folder_name: str
    sequence: str
    sensor: str
    fmt: str
    scan_paths: list[Path]
    timestamps_ns: np.ndarray
    trajectory: Trajectory
    timed: bool
    livox: bool
    note: str = ""  # said once in the report (e.g. an unknown sensor's generic preprocessing)

    @property
    def origin(self) -> str:
        """Where the scans come from (prepare.json `source`, error messages)."""
        return str(self.scan_paths[0].parent)

    def read_timed(
        self, indices: Sequence[int]
    ) -> Iterator[tuple[np.ndarray, np.ndarray | None, str]]:
        """(points, firing times s or None, file name) of the scans at `indices`, in that order."""
        for i in indices:
            path = self.scan_paths[i]
            yield (*read_timed_points(path, self.fmt), str(path))

    def fingerprint(self) -> dict:
        """What the output depends on in the source: scan names and sizes, the bytes of the first
        and last scans, the poses (hashes; reading every scan would cost a full pass)."""
        sizes = [p.stat().st_size for p in self.scan_paths]
        names = "\n".join(p.name for p in self.scan_paths)
        edges = hashlib.sha256()
        for path in dict.fromkeys([self.scan_paths[0], self.scan_paths[-1]]):  # in order, once
            edges.update(path.read_bytes())
        return {
            "edge_scans_sha256": edges.hexdigest(),
            "scans": len(self.scan_paths),
            "names_sha256": hashlib.sha256(names.encode()).hexdigest(),
            "bytes": int(sum(sizes)),
            "sizes_sha256": hashlib.sha256(np.array(sizes, np.int64).tobytes()).hexdigest(),
            "poses_sha256": trajectory_hash(self.trajectory),
        }


def trajectory_hash(trajectory: Trajectory) -> str:
    """sha256 of the pose stamps and values (a moved or re-timed ground truth changes it)."""
    digest = hashlib.sha256(np.ascontiguousarray(trajectory.stamps_ns, np.int64).tobytes())
    digest.update(np.ascontiguousarray(trajectory.poses, np.float64).tobytes())
    return digest.hexdigest()


def discover(
    raw: str | Path,
    dataset: str = "helipr",
    sensors: tuple[str, ...] | None = None,
    numbered: dict[str, int] | None = None,
) -> list[RawSource]:
    """Every sensor of every drive under `raw` (sorted by output folder name).

    numbered (NCLT): dates already prepared -> their NCLT number (`nclt_numbers` of the output
    root); they keep it, and new dates take the next numbers in date order.

    Raises ValueError naming the folder or file when nothing is found, a ground-truth file is
    missing, or a name does not map to `<Place><NN>-<Sensor>`.
    """
    raw = Path(raw)
    if not raw.is_dir():
        raise ValueError(f"{raw}: not a directory")
    finders = {"helipr": _helipr, "mulran": _mulran, "nclt": lambda r: _nclt(r, numbered or {})}
    if dataset not in finders:
        raise ValueError(f"unknown raw dataset {dataset!r}; known: {', '.join(DATASETS)}")
    found = sorted(finders[dataset](raw), key=lambda s: s.folder_name)
    if sensors:
        unknown = sorted(set(sensors) - set(_known_sensors(dataset)))
        if unknown:
            raise ValueError(
                f"unknown sensor {', '.join(unknown)} for {dataset}; known: "
                f"{', '.join(_known_sensors(dataset))}"
            )
        found = [s for s in found if s.sensor in sensors]
    if not found:
        wanted = f" for sensors {', '.join(sensors)}" if sensors else ""
        raise ValueError(
            f"{raw}: no {dataset} raw sequences{wanted} (layouts: see `helios prepare --help`)"
        )
    return found


def _known_sensors(dataset: str) -> tuple[str, ...]:
    from helios_lpr.sensors.extrinsics import HELIPR_SENSORS

    return {"helipr": HELIPR_SENSORS, "mulran": ("OS1",), "nclt": ("HDL32",)}[dataset]


def _sequence_dirs(raw: Path, has) -> list[Path]:
    """`raw` itself when it is a sequence folder, else its sub-folders that are."""
    if has(raw):
        return [raw]
    return [p for p in sorted(raw.iterdir()) if p.is_dir() and has(p)]


def _folder_name(sequence: str, sensor: str, where: Path) -> str:
    from helios_lpr.types import FolderName

    name = f"{sequence}-{sensor}"
    try:
        FolderName.parse(name)
    except ValueError:
        raise ValueError(
            f"{where}: sequence folder {sequence!r} does not give a <Place><NN>-<Sensor> name "
            f"({name!r}); rename it like Town01"
        ) from None
    return name


def _stamped_scans(folder: Path, scale_ns: int = 1) -> tuple[list[Path], np.ndarray]:
    """`*.bin` under `folder` whose names are integer stamps (x scale_ns), time-sorted."""
    paths = sorted(folder.glob("*.bin"))
    if not paths:
        raise ValueError(f"{folder}: no .bin scans")
    odd = [p.name for p in paths if not p.stem.isdigit()]
    if odd:
        raise ValueError(f"{folder}: {len(odd)} scan names are not integer stamps ({odd[:3]})")
    values = [int(p.stem) * scale_ns for p in paths]
    too_big = [p.name for p, v in zip(paths, values, strict=True) if v >= 2**63]
    if too_big:
        raise ValueError(
            f"{folder}: scan name {too_big[0]} is not a stamp that fits 64-bit nanoseconds"
        )
    stamps = np.array(values, np.int64)
    order = np.argsort(stamps, kind="stable")
    return [paths[i] for i in order], stamps[order]


def _helipr(raw: Path) -> list[RawSource]:
    from helios_lpr.io.poses import load_helipr_gt
    from helios_lpr.sensors.extrinsics import HELIPR_SENSORS

    out = []
    for seq in _sequence_dirs(raw, lambda p: (p / "LiDAR").is_dir()):
        for sensor in HELIPR_SENSORS:
            folder = seq / "LiDAR" / sensor
            if not folder.is_dir():
                continue
            name = _folder_name(seq.name, sensor, folder)
            gt_path = seq / "LiDAR_GT" / f"{sensor}_gt.txt"
            if not gt_path.is_file():
                raise ValueError(f"{gt_path}: missing (ground truth of {folder})")
            stamps, poses = load_helipr_gt(gt_path)
            order = np.argsort(stamps, kind="stable")
            paths, scan_stamps = _stamped_scans(folder)
            out.append(
                RawSource(
                    name,
                    seq.name,
                    sensor,
                    sensor.lower(),
                    paths,
                    scan_stamps,
                    Trajectory(stamps[order], poses[order], str(gt_path)),
                    True,
                    sensor == "Avia",
                )
            )
    return out


def _mulran_scans(seq: Path) -> Path | None:
    for folder in (seq / "sensor_data" / "Ouster", seq / "Ouster"):
        if folder.is_dir():
            return folder
    return None


def _mulran(raw: Path) -> list[RawSource]:
    from helios_lpr.io.poses import load_mulran_poses

    out = []
    for seq in _sequence_dirs(raw, lambda p: _mulran_scans(p) is not None):
        folder = _mulran_scans(seq)
        pose_path = seq / "global_pose.csv"
        if not pose_path.is_file():
            raise ValueError(f"{pose_path}: missing (poses of {folder})")
        stamps, base = load_mulran_poses(pose_path)
        order = np.argsort(stamps, kind="stable")
        sensor_poses = base[order] @ _pose(*MULRAN_OUSTER_IN_BASE)
        paths, scan_stamps = _stamped_scans(folder)
        out.append(
            RawSource(
                _folder_name(seq.name, "OS1", folder),
                seq.name,
                "OS1",
                "mulran",
                paths,
                scan_stamps,
                Trajectory(stamps[order], sensor_poses, str(pose_path)),
                False,
                False,
            )
        )
    return out


def nclt_numbers(out: str | Path) -> dict[str, int]:
    """Date -> NN of the `NCLT<NN>-HDL32` folders already prepared under `out` (their
    prepare.json records the date as `sequence`)."""
    import json

    numbers = {}
    for marker in sorted(Path(out).glob("NCLT[0-9][0-9]-HDL32/prepare.json")):
        try:
            date = json.loads(marker.read_text()).get("sequence")
        except (OSError, ValueError):
            continue  # the folder check of `prepare` names the unreadable file
        if isinstance(date, str):
            numbers[date] = int(marker.parent.name[4:6])
    return numbers


def _nclt_numbering(dates: list[Path], numbered: dict[str, int]) -> list[tuple[int, Path]]:
    """Known dates keep their number; new ones follow the highest in date order."""
    following = max(numbered.values(), default=0) + 1
    out = []
    for seq in dates:  # sorted by name = by date
        if seq.name in numbered:
            out.append((numbered[seq.name], seq))
        else:
            out.append((following, seq))
            following += 1
    return out


def _nclt(raw: Path, numbered: dict[str, int]) -> list[RawSource]:
    out = []
    dates = _sequence_dirs(raw, lambda p: (p / "velodyne_sync").is_dir())
    for number, seq in _nclt_numbering(dates, numbered):
        folder = seq / "velodyne_sync"
        gt_name = f"groundtruth_{seq.name}.csv"
        candidates = [seq / gt_name, seq.parent / gt_name]
        gt_path = next((p for p in candidates if p.is_file()), None)
        if gt_path is None:
            raise ValueError(
                f"{candidates[0]}: missing (ground truth of {folder}; also looked in {seq.parent})"
            )
        stamps, body = load_nclt_ground_truth(gt_path)
        # sensor frame as load_scan returns it (x, -y, -z of the z-down Velodyne) in a z-up world
        flip = np.diag([1.0, -1.0, -1.0, 1.0])
        sensor_poses = flip @ body @ _pose(*NCLT_VELODYNE_IN_BODY) @ flip
        paths, scan_stamps = _stamped_scans(folder, scale_ns=1000)
        name = _folder_name(f"NCLT{number:02d}", "HDL32", folder)
        out.append(
            RawSource(
                name,
                seq.name,
                "HDL32",
                "nclt",
                paths,
                scan_stamps,
                Trajectory(stamps, sensor_poses, str(gt_path)),
                False,
                False,
            )
        )
    return out


def load_nclt_ground_truth(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """NCLT `groundtruth_<date>.csv` (utime us, x, y, z, roll, pitch, yaw rad; body pose) ->
    (stamps_ns (K,) int64 sorted, poses (K, 4, 4)); rows with NaN (the file has some) dropped."""
    from scipy.spatial.transform import Rotation

    from helios_lpr.io.tables import ANY_DELIMITER, parse_int64, read_numeric_rows

    rows = read_numeric_rows(path, 7, ANY_DELIMITER)
    stamps = parse_int64(path, rows[:, 0]) * 1000
    try:
        values = rows[:, 1:].astype(np.float64)  # (K, 6); NaN allowed here, dropped below
    except ValueError:
        raise ValueError(f"{path}: a pose value is not a number") from None
    keep = np.all(np.isfinite(values), axis=1)
    stamps, values = stamps[keep], values[keep]
    if len(stamps) == 0:
        raise ValueError(f"{path}: no finite pose rows")
    order = np.argsort(stamps, kind="stable")
    stamps, values = stamps[order], values[order]
    poses = np.tile(np.eye(4), (len(stamps), 1, 1))
    poses[:, :3, :3] = Rotation.from_euler("xyz", values[:, 3:]).as_matrix()  # Rz Ry Rx
    poses[:, :3, 3] = values[:, :3]
    return stamps, poses


def _pose(translation_m: tuple[float, ...], rpy_deg: tuple[float, ...]) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_euler("xyz", rpy_deg, degrees=True).as_matrix()
    pose[:3, 3] = translation_m
    return pose


def read_timed_points(path: Path, fmt: str) -> tuple[np.ndarray, np.ndarray | None]:
    """(N, 4) float32 points as `io.load_scan` returns them and (N,) firing times in s after the
    stamp (None for layouts without times). Records with NaN/inf are dropped from both."""
    from helios_lpr.io.records import TIME_FIELDS, load_records, resolve_format
    from helios_lpr.io.scans import finite_rows, records_to_points

    layout = resolve_format(path, fmt)
    records = load_records(path, layout)
    points = records_to_points(records, layout)
    if layout not in TIME_FIELDS:
        return np.compress(finite_rows(points), points, axis=0), None
    field, scale = TIME_FIELDS[layout]
    times = records[field].astype(np.float64) * scale
    keep = finite_rows(points) & np.isfinite(times)
    return points[keep], times[keep]
