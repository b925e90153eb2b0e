"""`helios prepare`: raw drives (HeLiPR, MulRan, NCLT) -> benchmark folders."""

from __future__ import annotations

from pathlib import Path

import typer

from helios_lpr.cli.app import app, fail


@app.command("prepare")
def prepare_cmd(
    paths: list[Path] = typer.Argument(
        ..., help="A raw sequence folder or a folder of them; or ROS bags (.bag, .db3, .mcap)."
    ),
    out: Path = typer.Option(..., "--out", help="Root to write <Place><NN>-<Sensor>/ folders to."),
    dataset: str = typer.Option("helipr", "--dataset", help="Raw layout: helipr, mulran or nclt."),
    sensors: str = typer.Option(
        "", "--sensors", help="Comma-separated sensors to prepare (default: all found)."
    ),
    topic: list[str] = typer.Option([], "--topic", help="Bags: LiDAR topic(s) to prepare."),
    sensor: str = typer.Option(None, "--sensor", help="Bags: sensor name of the one topic."),
    poses_topic: str = typer.Option(
        None, "--poses-topic", help="Bags: nav_msgs/Odometry or PoseStamped topic (else /tf)."
    ),
    sequence: str = typer.Option(None, "--sequence", help="Bags: <Place><NN> name of one bag."),
    odometry: str = typer.Option(
        None, "--odometry", help="Bags without poses: kiss-icp LiDAR odometry on the clouds."
    ),
    workers: int = typer.Option(1, "--workers", help="Sequences prepared in parallel processes."),
    keyframe_m: float = typer.Option(5.0, "--keyframe-m", help="Keyframe spacing (m)."),
    max_range_m: float = typer.Option(100.0, "--max-range-m", help="Range crop (m)."),
    n_points: int = typer.Option(8192, "--points", help="Points per benchmark scan (>= 8)."),
    undistort: bool = typer.Option(
        True, "--undistort/--no-undistort", help="Motion undistortion by per-point firing time."
    ),
    seed: int = typer.Option(0, "--seed", help="Seed of the padding draws (with each stamp)."),
    voxel_search: str = typer.Option(
        "bisect", "--voxel-search", help="Voxel-size search: bisect (fast) or linear (toolbox)."
    ),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar."),
) -> None:
    """Turn raw drives or ROS bags into the HeLiPR benchmark layout, as the HeLiPR toolbox does:
    motion undistortion from the poses, the Livox FOV crop, 5 m keyframes, 100 m crop, 8192
    points, /100, trajectory.csv and poses.csv.

    Layouts: HeLiPR <seq>/LiDAR/<Sensor>/<ns>.bin + <seq>/LiDAR_GT/<Sensor>_gt.txt; MulRan
    <seq>/sensor_data/Ouster/<ns>.bin + <seq>/global_pose.csv; NCLT <date>/velodyne_sync/<us>.bin
    + groundtruth_<date>.csv. Bags: ROS 1 .bag (or a folder of split bags), ROS 2 .db3/.mcap (a
    file or a bag folder); every PointCloud2 / Livox CustomMsg topic is one sequence, named
    <bag name>-<sensor>; poses from --poses-topic or /tf. Resumable: finished folders are
    skipped, a folder that is not a finished output of the same source is refused.

    Examples:\n
      helios simulate --preset tiny --raw --out data/tiny\n
      helios prepare data/tiny/raw --out data/tiny_prepared\n
      helios prepare /data/HeLiPR/Roundabout01 --out data/helipr --sensors Avia,Aeva --workers 4\n
      helios prepare /data/MulRan --dataset mulran --out data/mulran\n
      helios prepare Yard01.mcap --out data/robot --poses-topic /odometry\n
      helios prepare Yard01.bag --out data/robot --odometry kiss-icp
    """
    from helios_lpr.io.bags import BagError, is_bag
    from helios_lpr.preparation import DATASETS, PrepareOptions

    if dataset not in DATASETS:
        fail(f"unknown --dataset {dataset!r}; choose one of {', '.join(DATASETS)}")
    if workers < 1:
        fail("--workers must be >= 1")
    try:
        options = PrepareOptions(keyframe_m, max_range_m, n_points, undistort, seed, voxel_search)
    except ValueError as exc:
        fail(str(exc))
    bags = [p for p in paths if is_bag(p)]
    try:
        if bags:
            choices = (tuple(topic), sensor, poses_topic, sequence, odometry)
            reports = _prepare_bags(paths, bags, out, options, choices, workers, progress)
        else:
            reports = _prepare_raw(paths, out, dataset, options, sensors, workers, progress)
    except (OSError, ValueError, BagError) as exc:
        fail(str(exc))
    _print_reports(reports)
    typer.echo(f"wrote {out}")


def _prepare_raw(paths, out, dataset, options, sensors, workers, progress):
    from helios_lpr.preparation import prepare

    if len(paths) != 1:
        fail(f"give one raw folder (got {len(paths)}); several paths must all be bags")
    chosen = tuple(s.strip() for s in sensors.split(",") if s.strip()) or None
    return prepare(paths[0], out, dataset, options, chosen, workers, progress)


def _prepare_bags(paths, bags, out, options, choices, workers, progress):
    from helios_lpr.preparation.bags import prepare_bags

    others = [str(p) for p in paths if p not in bags]
    if others:
        fail(f"{others[0]}: not a bag; give either bags or one raw folder")
    topics, sensor, poses_topic, sequence, odometry = choices
    return prepare_bags(
        bags, out, options, topics, sensor, poses_topic, sequence, workers, progress, odometry
    )


def _print_reports(reports) -> None:
    for r in reports:
        state = "skipped (already prepared)" if r.skipped else "written"
        extra = (
            f", {r.outside_ground_truth} outside the ground truth" if r.outside_ground_truth else ""
        )
        deskew = "undistorted" if r.undistorted else "not undistorted"
        note = f" ({r.note})" if r.note else ""
        typer.echo(
            f"{r.folder}: {r.keyframes} keyframes of {r.scans} scans{extra}, {deskew}, "
            f"{state}{note}"
        )
