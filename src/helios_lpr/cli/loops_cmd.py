"""`helios loops`: loop closures of recordings (bags or benchmark folders) as CSV, g2o or a bag."""

from __future__ import annotations

from pathlib import Path

import typer

from helios_lpr.cli.app import app, fail


@app.command("loops")
def loops_cmd(
    inputs: list[Path] = typer.Argument(
        ..., help="ROS bags (prepared first) or <Place><NN>-<Sensor> benchmark folders."
    ),
    database: Path = typer.Option(..., "--db", help="Place database (SQLite; created if missing)."),
    outputs: list[Path] = typer.Option(
        ..., "--out", help="closures.csv, .g2o, .mcap, .db3 or .bag (repeatable)."
    ),
    plot: Path = typer.Option(None, "--plot", help="PNG of the trajectories and closure edges."),
    report: Path = typer.Option(
        None, "--report", help="Folder for report.html (counts, closure picture, closure list)."
    ),
    prepared: Path = typer.Option(
        None, "--prepared", help="Bags: root of their benchmark folders (default: <db>_prepared)."
    ),
    topic: list[str] = typer.Option([], "--topic", help="Bags: LiDAR topic(s)."),
    poses_topic: str = typer.Option(None, "--poses-topic", help="Bags: Odometry/PoseStamped."),
    odometry: str = typer.Option(None, "--odometry", help="Bags without poses: kiss-icp."),
    method: str = typer.Option(None, "--method", help="New databases: model or solid/scancontext."),
    weights: str = typer.Option(None, "--weights", help="Model weights (models only)."),
    k: int = typer.Option(5, "-k", "--k", help="Candidates verified per scan."),
    exclude_recent_s: float = typer.Option(
        30.0, "--exclude-recent-s", help="A sequence's own places newer than t - this are skipped."
    ),
    min_fitness: float = typer.Option(0.5, "--min-fitness", help="GICP fitness of a closure."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar."),
) -> None:
    """Every scan, in time order, queries the place database (k candidates, GICP-verified), then
    joins it; its best candidate is a closure (verified at --min-fitness, else rejected).

    Outputs: CSV (query/match sequence and stamp ns, fitness, verified, 4x4 T_match_query), g2o
    (VERTEX_SE3:QUAT + EDGE_SE3:QUAT of the verified), a bag of pose_graph_tools_msgs/PoseGraphEdge
    on /loop_closures plus LIO-SAM's \\[t_cur, t_prev] on /lio_loop/loop_closure_detection.
    --plot: PNG, verified edges green, rejected red; --report DIR: DIR/report.html with that
    picture embedded (one self-contained file), the counts and the closure list.

    Examples:\n
      helios loops Yard01.mcap Yard02.mcap --db yard.sqlite --method solid --out closures.csv
      --out closures.g2o --out closures.mcap --plot closures.png --report reports/yard\n
      helios loops Yard01.mcap --db yard.sqlite --method solid --out closures.csv --report r
      (several sessions recorded one after another in one bag)\n
      helios loops data/robot/Yard01-Ouster --db yard.sqlite --out loops.csv
    """
    from tqdm import tqdm

    from helios_lpr.io.bags import BagError
    from helios_lpr.places import PlaceDatabase
    from helios_lpr.places.loops import (
        SUFFIXES,
        find_loops,
        plot_closures,
        write_closures,
        write_loops_report,
    )
    from helios_lpr.preparation.bags import benchmark_folders

    bad = [str(p) for p in outputs if p.suffix not in SUFFIXES]
    if bad:
        fail(f"{bad[0]}: unknown closure format; use one of {', '.join(SUFFIXES)}")
    try:
        root = prepared or database.with_name(database.stem + "_prepared")
        folders = benchmark_folders(inputs, root, tuple(topic), poses_topic, odometry, progress)
        new = not database.is_file()
        with PlaceDatabase.open(database, (method or "helios-s") if new else method, weights) as db:
            with tqdm(desc="loops", unit="scan", disable=not progress) as bar:
                result = find_loops(db, folders, k, exclude_recent_s, min_fitness, bar.update)
        for path in outputs:
            write_closures(result, path)
        if plot is not None:
            plot_closures(result, plot)
        if report is not None:
            notes = {"inputs": [str(p) for p in inputs], "database": str(database), "k": k,
                     "min_fitness": min_fitness, "exclude_recent_s": exclude_recent_s}  # fmt: skip
            page = write_loops_report(result, report, notes=notes)
    except (OSError, ValueError, BagError) as exc:
        fail(str(exc))
    verified = sum(c.verified for c in result.closures)
    typer.echo(
        f"{len(result.vertices)} scans, {verified} verified closures, "
        f"{len(result.closures) - verified} rejected; wrote {', '.join(map(str, outputs))}"
        + (f", {page}" if report is not None else "")
    )
