"""`prepare()`: raw drives -> benchmark folders, the HeLiPR toolbox's steps (PROTOCOL.md 1.2).

Per sensor of a drive: scans outside the ground truth's time span are left out (counted in
`prepare.json`); the pose of each scan is the trajectory interpolated at its stamp; 5 m keyframes
(`io.benchmark.select_keyframes` on the 3-D sensor positions); per keyframe: undistortion with the
per-point firing times (`undistort.undistort`), the Livox FOV crop (Avia), then
`io.preprocess.to_benchmark` (100 m crop, 8192 points, /100; the padding draws come from
`default_rng([seed, stamp])`, so the output does not depend on the order or the worker count).

Resumable: a folder is written under `ROOT/.partial/`, checked with `io.load_sequence`, given a
`prepare.json` and only then renamed to `ROOT/<Place><NN>-<Sensor>` (one atomic rename), so an
interrupted run leaves no folder that looks finished, and a rerun removes the work folders of
processes that no longer run. A rerun skips the folders whose `prepare.json` records the same
options and the same source (`fingerprint()`: scan names and sizes, the bytes of the first and
last scans, a hash of the poses; for bags the files, topic, stamps and poses) and
refuses a folder without one, with other options or from a source that changed since.

Firing times are range-checked (`check_firing_times`): offsets beyond about one sweep are refused
rather than undistorting by the wrong unit.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from helios_lpr.atomic import write_text
from helios_lpr.preparation.sources import RawSource, discover, nclt_numbers, read_timed_points
from helios_lpr.preparation.undistort import Trajectory, undistort

MARKER = "prepare.json"
PARTIAL = ".partial"
FORMAT_VERSION = 2  # 2: prepare.json records `source_fingerprint`
SWEEP_TOLERANCE = 1.5  # firing times within this many scan periods of the stamp
MIN_PERIOD_S = 0.05
MAX_PERIOD_S = 0.2  # 5 Hz: LiDARs sweep in at most this, however sparse the scans kept
MIN_POINTS = 8


class ScanSource(Protocol):
    """What `prepare_sequence` needs of a source (`RawSource`, `preparation.bags.BagSource`)."""

    folder_name: str
    sequence: str
    sensor: str
    timestamps_ns: np.ndarray  # (N,) int64 increasing, one per scan
    trajectory: Trajectory  # sensor -> world
    timed: bool
    livox: bool
    note: str

    @property
    def origin(self) -> str: ...

    def read_timed(
        self, indices: Sequence[int]
    ) -> Iterator[tuple[np.ndarray, np.ndarray | None, str]]: ...

    def fingerprint(self) -> dict: ...


@dataclass(frozen=True)
class PrepareOptions:
    """What a prepared folder depends on (recorded in its prepare.json)."""

    keyframe_m: float = 5.0
    max_range_m: float = 100.0
    n_points: int = 8192
    undistort: bool = True
    seed: int = 0
    voxel_search: str = "bisect"

    def __post_init__(self) -> None:
        import math

        if not (math.isfinite(self.keyframe_m) and self.keyframe_m >= 0):
            raise ValueError(f"--keyframe-m must be a finite number >= 0, got {self.keyframe_m}")
        if not (math.isfinite(self.max_range_m) and self.max_range_m > 0):
            raise ValueError(f"--max-range-m must be a finite number > 0, got {self.max_range_m}")
        if self.n_points < MIN_POINTS:
            # a cloud around the sensor spans 8 octants: no voxel size gives fewer than 8 voxels
            raise ValueError(f"--points must be >= {MIN_POINTS}, got {self.n_points}")
        if self.voxel_search not in ("bisect", "linear"):
            raise ValueError(f"--voxel-search must be bisect or linear, got {self.voxel_search!r}")


@dataclass
class SequenceReport:
    """Outcome for one output folder: scans in the source, outside the ground truth, written."""

    folder: str
    scans: int
    outside_ground_truth: int
    keyframes: int
    undistorted: bool
    skipped: bool  # already prepared with the same options
    note: str = ""  # e.g. an unknown sensor, prepared with the generic steps


def prepare(
    raw: str | Path,
    out: str | Path,
    dataset: str = "helipr",
    options: PrepareOptions | None = None,
    sensors: tuple[str, ...] | None = None,
    workers: int = 1,
    progress: bool = True,
) -> list[SequenceReport]:
    """Prepare every drive x sensor under `raw` into `out`; returns one report per folder.

    Folders already prepared with the same options from the same source are skipped; a folder
    in `out` without a prepare.json, prepared with other options or from a source that changed
    since (scan names, sizes, poses) raises ValueError before any work.
    """
    numbered = nclt_numbers(out) if dataset == "nclt" else None
    sources = discover(raw, dataset, sensors, numbered)
    return prepare_sources(sources, out, options, workers, progress)


def prepare_sources(
    sources: Sequence[ScanSource],
    out: str | Path,
    options: PrepareOptions | None = None,
    workers: int = 1,
    progress: bool = True,
) -> list[SequenceReport]:
    """`prepare` on sources already found (raw trees or bags, `preparation.bags`)."""
    from tqdm import tqdm

    options = options or PrepareOptions()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    done = {s.folder_name: _finished(out / s.folder_name, s, options) for s in sources}
    todo = [s for s in sources if done[s.folder_name] is None]
    reports = {name: report for name, report in done.items() if report is not None}
    _remove_stale_partials(out / PARTIAL)
    total = sum(len(s.timestamps_ns) for s in todo)
    with tqdm(total=total, desc="prepare", unit="scan", disable=not progress) as bar:
        if workers <= 1:
            for source in todo:
                reports[source.folder_name] = prepare_sequence(source, out, options, bar.update)
        else:
            with ProcessPoolExecutor(max_workers=workers) as pool:
                jobs = [(s, str(out), options) for s in todo]
                for report in pool.map(_job, jobs):
                    reports[report.folder] = report
                    bar.update(report.scans)
    return [reports[s.folder_name] for s in sources]


def _remove_stale_partials(partial: Path) -> None:
    """Work folders `<name>.<pid>.<random>` of processes that no longer run (a killed prepare)."""
    if not partial.is_dir():
        return
    for entry in partial.iterdir():
        parts = entry.name.rsplit(".", 2)
        pid = int(parts[1]) if len(parts) == 3 and parts[1].isdigit() else None
        if pid is not None and not _running(pid):
            shutil.rmtree(entry, ignore_errors=True)


def _running(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _job(args: tuple) -> SequenceReport:
    source, out, options = args
    return prepare_sequence(source, Path(out), options)


def _finished(folder: Path, source: ScanSource, options: PrepareOptions) -> SequenceReport | None:
    """The report of a finished folder, None when it does not exist; raises for a folder that is
    not a finished `prepare` output of the same source and options."""
    if not folder.exists():
        return None
    marker = folder / MARKER
    if not marker.is_file():
        raise ValueError(
            f"{folder}: exists but has no {MARKER}, so it is not a finished `helios prepare` "
            "output (half-written or from elsewhere); delete it or choose another --out"
        )
    try:
        record = json.loads(marker.read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise ValueError(f"{marker}: unreadable ({error})") from None
    if record.get("options") != asdict(options) or record.get("sensor") != source.sensor:
        raise ValueError(
            f"{marker}: prepared with {record.get('options')} for sensor {record.get('sensor')}, "
            f"now {asdict(options)} for {source.sensor}; delete the folder or choose another --out"
        )
    recorded = record.get("source_fingerprint")  # absent in format version 1: not checked
    if recorded is not None and (recorded != source.fingerprint() or
                                 record.get("source") != source.origin):  # fmt: skip
        changed = sorted(k for k, v in source.fingerprint().items() if recorded.get(k) != v)
        raise ValueError(
            f"{marker}: prepared from {record.get('source')}, whose data changed since "
            f"({', '.join(changed) or 'source'} differ); delete the folder or choose another --out"
        )
    return SequenceReport(**{**record["report"], "skipped": True})


def prepare_sequence(
    source: ScanSource,
    out: Path,
    options: PrepareOptions,
    tick: Callable[[int], None] | None = None,
) -> SequenceReport:
    """Write `out/<source.folder_name>` (through `out/.partial/`, renamed when complete)."""
    from helios_lpr.io.benchmark import select_keyframes

    inside = source.trajectory.covers(source.timestamps_ns)
    indices = np.flatnonzero(inside)
    stamps = source.timestamps_ns[inside]
    if len(stamps) == 0:
        raise ValueError(
            f"{source.origin}: no scan within the ground truth's time span "
            f"({source.trajectory.source})"
        )
    poses = source.trajectory.interpolate(stamps)  # (N, 4, 4) sensor -> world at each stamp
    keys = select_keyframes(poses[:, :3, 3], options.keyframe_m)
    if tick is not None:
        tick(len(source.timestamps_ns) - len(keys))  # the scans between keyframes are not read
    report = SequenceReport(
        source.folder_name,
        len(source.timestamps_ns),
        int(np.count_nonzero(~inside)),
        len(keys),
        options.undistort and source.timed,
        False,
        source.note,
    )
    partial = out / PARTIAL
    partial.mkdir(parents=True, exist_ok=True)
    prefix = f"{source.folder_name}.{os.getpid()}."
    work = Path(tempfile.mkdtemp(prefix=prefix, dir=partial))
    try:
        folder = work / source.folder_name
        scans = source.read_timed([int(indices[k]) for k in keys])
        _write_folder(folder, source, scans, stamps[keys], poses[keys], options, tick)
        _write_marker(folder / MARKER, source, options, report)
        os.rename(folder, out / source.folder_name)  # atomic: the folder appears complete
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return report


def _write_folder(
    folder: Path,
    source: ScanSource,
    scans: Iterable[tuple[np.ndarray, np.ndarray | None, str]],
    stamps: np.ndarray,
    poses: np.ndarray,
    options: PrepareOptions,
    tick: Callable[[int], None] | None,
) -> None:
    """Scans one by one (memory stays flat), then trajectory.csv and poses.csv; read back."""
    from helios_lpr.geometry import pose_to_xyzquat
    from helios_lpr.io.benchmark import write_poses_csv, write_scan, write_trajectory
    from helios_lpr.io.sequences import load_sequence

    period_s = _scan_period_s(source.timestamps_ns)
    for (points, times_s, where), stamp in zip(scans, stamps, strict=True):
        scan = prepare_points(points, times_s, source, int(stamp), options, where, period_s)
        write_scan(folder / "LiDAR" / f"{int(stamp)}.bin", scan, options.n_points)
        if tick is not None:
            tick(1)
    folder.mkdir(parents=True, exist_ok=True)
    write_trajectory(folder / "trajectory.csv", stamps, poses[:, :2, 3])
    write_poses_csv(folder / "poses.csv", stamps, pose_to_xyzquat(poses))
    load_sequence(folder)  # rows and files agree, stamps increase


def _scan_period_s(stamps_ns: np.ndarray) -> float:
    """Median time between scans (s); 0.1 s (10 Hz) for a single scan."""
    gaps = np.diff(np.asarray(stamps_ns, np.int64))
    return float(np.median(gaps)) * 1e-9 if len(gaps) else 0.1


def check_firing_times(times_s: np.ndarray, period_s: float, where: str) -> None:
    """Refuse firing times outside about one sweep around the stamp: [-1.5, +1.5] x the scan
    period (clipped to 0.05-0.2 s), spanning at most that (absolute seconds, milliseconds or a
    shifted clock would otherwise move the cloud by metres while reporting "undistorted")."""
    if len(times_s) == 0:
        return
    low, high = float(np.min(times_s)), float(np.max(times_s))
    limit = SWEEP_TOLERANCE * min(max(period_s, MIN_PERIOD_S), MAX_PERIOD_S)
    if low < -limit or high > limit or high - low > limit:
        raise ValueError(
            f"{where}: per-point firing times run from {low:.6g} s to {high:.6g} s after the "
            f"stamp, beyond one sweep (scan period {period_s:.3g} s): another unit or clock? "
            "(--no-undistort skips them)"
        )


def prepare_points(
    points: np.ndarray,
    times_s: np.ndarray | None,
    source: ScanSource,
    stamp_ns: int,
    options: PrepareOptions,
    where: str,
    period_s: float = 0.1,
) -> np.ndarray:
    """(N, 4) points of one raw scan + firing times -> (n_points, 4) float32 benchmark scan
    (module docstring)."""
    from helios_lpr.io.preprocess import crop_livox_fov, to_benchmark

    if len(points) == 0:
        raise ValueError(f"{where}: no finite points (empty cloud)")
    if options.undistort and times_s is not None:
        check_firing_times(times_s, period_s, where)
        points = undistort(points, times_s, stamp_ns, source.trajectory)
    if source.livox:
        points = crop_livox_fov(points)  # toolbox step 2, after undistortion as in the toolbox
    rng = np.random.default_rng([int(options.seed), int(stamp_ns)])
    return to_benchmark(
        points,
        rng,
        options.max_range_m,
        options.n_points,
        intensity_full_scale=1.0,
        source=where,
        search=options.voxel_search,
    )


def prepare_scan(
    path: Path, source: RawSource, stamp_ns: int, options: PrepareOptions
) -> np.ndarray:
    """One raw scan file -> (n_points, 4) float32 benchmark scan (module docstring)."""
    points, times_s = read_timed_points(path, source.fmt)
    period_s = _scan_period_s(source.timestamps_ns)
    return prepare_points(points, times_s, source, stamp_ns, options, str(path), period_s)


def _write_marker(
    path: Path, source: ScanSource, options: PrepareOptions, report: SequenceReport
) -> None:
    record = {
        "format_version": FORMAT_VERSION,
        "generator": "helios prepare",
        "source": source.origin,
        "source_fingerprint": source.fingerprint(),
        "sequence": source.sequence,
        "sensor": source.sensor,
        "ground_truth": source.trajectory.source,
        "options": asdict(options),
        "report": asdict(report),
    }
    write_text(path, json.dumps(record, indent=2, sort_keys=True) + "\n")


__all__ = [
    "MARKER",
    "PrepareOptions",
    "ScanSource",
    "SequenceReport",
    "Trajectory",
    "prepare",
    "prepare_scan",
    "prepare_points",
    "prepare_sequence",
    "prepare_sources",
    "read_timed_points",
]
