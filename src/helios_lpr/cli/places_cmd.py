"""`helios places add` / `helios places query`: the loop-closure place database from the shell."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import typer

from helios_lpr.cli.app import app, check_output, fail
from helios_lpr.places.database import is_url

TOKEN_OPTION = typer.Option(
    None, "--token", envvar="HELIOS_TOKEN", help="Bearer token of a service URL (helios token add)."
)

places_app = typer.Typer(
    help="Persistent place database (SQLite + faiss) for loop closure: add scans, query them.",
    no_args_is_help=True,
)
app.add_typer(places_app, name="places")


def _scans(folder: Path):
    """(row, path, stamp_s, pose or None) of a benchmark folder, in time order."""
    import numpy as np

    from helios_lpr.io import load_sequence

    seq = load_sequence(folder)
    for row in np.argsort(seq.timestamps_ns, kind="stable"):
        pose = None if seq.poses is None else seq.poses[row]
        yield int(row), seq.scan_paths[row], int(seq.timestamps_ns[row]) / 1e9, pose


def _bag_folders(database: str, inputs: list[Path], topics: list[str]) -> list[Path]:
    """Bags among `inputs` prepared into `<db stem>_prepared/` (`places_prepared/` for a service
    URL) as benchmark folders; folders are kept as given."""
    from helios_lpr.preparation.bags import benchmark_folders

    if is_url(database):
        root = Path("places_prepared")
    else:
        path = Path(database)
        root = path.with_name(path.stem + "_prepared")
    return benchmark_folders(inputs, root, tuple(topics))


@places_app.command("add")
def add_cmd(
    database: str = typer.Argument(
        ..., help="SQLite file of the database (created if missing), or http://HOST:PORT."
    ),
    folders: list[Path] = typer.Argument(
        ..., help="<Place><NN>-<Sensor> benchmark folders, or ROS bags (prepared first)."
    ),
    method: str | None = typer.Option(
        None,
        "--method",
        help="Model (helios-s, ...) or solid / scancontext; new databases: "
        "default helios-s; existing ones: the recorded method.",
    ),
    weights: str | None = typer.Option(
        None, "--weights", help="Checkpoint, run folder or safetensors file (models only)."
    ),
    clouds: bool = typer.Option(
        True, "--clouds/--no-clouds", help="Keep downsampled clouds for --verify queries."
    ),
    robot: str = typer.Option("", "--robot", help="Robot name recorded with each place."),
    topic: list[str] = typer.Option([], "--topic", help="Bags: LiDAR topic(s)."),
    token: str | None = TOKEN_OPTION,
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar."),
) -> None:
    """Describe every scan of the folders (time order) and add it, named by its folder. Bags are
    prepared into <db>_prepared/ first (`helios prepare`, resumable), their keyframes streamed.

    Scans already in the database (same folder and stamp) are skipped, so a stopped add resumes;
    two adds of one folder at once store each scan once. The sensor recorded with each place is
    the folder's <Sensor> part. A URL adds through a running `helios serve` (its method; the
    robot is the token's).

    Examples:\n
      helios places add map.sqlite data/test/Town01-Ouster data/test/Town01-Aeva --method solid\n
      helios places add map.sqlite data/test/Town02-Ouster   (the recorded method)\n
      helios places add map.sqlite runs/demo/data/test/Town01-Ouster --method helios-s
      --weights runs/demo/runs/helios-s\n
      helios places add map.sqlite Yard01.mcap --topic /ouster/points --method solid
    """
    from tqdm import tqdm

    from helios_lpr.io import load_scan

    try:
        if is_url(database) and (method is not None or weights is not None):
            raise ValueError(f"{database}: the service describes with its own method and weights")
        folders = _bag_folders(database, folders, topic)
        unique = list(dict.fromkeys(f.resolve() for f in folders))  # `add DB F F` adds F once
        items = [(f.name, item) for f in unique for item in _scans(f)]
        with _open(database, method=method, weights=weights, token=token) as db:
            have = db.known_stamps()
            todo = [(name, it) for name, it in items if (name, it[2]) not in have]
            for name, (_, path, stamp_s, pose) in tqdm(
                todo, desc="add", unit="scan", disable=not progress
            ):
                scan = load_scan(path, "benchmark")
                db.add(
                    scan, stamp_s, name, pose, keep_cloud=clouds, robot=robot, sensor=_sensor(name)
                )
            total = len(db)
        typer.echo(
            f"added {len(todo)} scans ({len(items) - len(todo)} already there) from "
            f"{len(unique)} folders; {database} holds {total} places"
        )
    except (ValueError, OSError) as exc:
        fail(str(exc))


def _sensor(folder_name: str) -> str:
    """The <Sensor> of a <Place><NN>-<Sensor> folder name ("" without one)."""
    return folder_name.rsplit("-", 1)[1] if "-" in folder_name else ""


def _open(database: str, token: str | None = None, **kwargs: Any) -> Any:
    """A file database (ValueError naming a missing one for readers) or a service client."""
    from helios_lpr.places import PlaceDatabase

    if is_url(database):
        if not token:
            raise ValueError(f"{database}: a service needs --token (or HELIOS_TOKEN)")
        return PlaceDatabase.open(database, token=token)
    return PlaceDatabase.open(Path(database), **kwargs)


def _match_json(m: Any) -> dict[str, Any]:
    return {
        "id": m.id,
        "sequence": m.sequence,
        "stamp_s": m.stamp_s,
        "distance": m.distance,
        "score": m.score,
        "relative_pose": None if m.relative_pose is None else m.relative_pose.tolist(),
        "robot": m.robot,
        "sensor": m.sensor,
    }


def _write_json(path: Path, data: dict[str, Any]) -> None:
    from helios_lpr.atomic import write_text

    write_text(path, json.dumps(data, indent=1))


@places_app.command("query")
def query_cmd(
    database: str = typer.Argument(
        ..., help="SQLite file of an existing place database, or http://HOST:PORT."
    ),
    folder: Path = typer.Argument(
        ..., help="<Place><NN>-<Sensor> folder whose scans query it, or a ROS bag (prepared first)."
    ),
    json_out: Path = typer.Option(..., "--json", help="Write the matches of every scan here."),
    k: int = typer.Option(5, "-k", "--k", help="Places per query."),
    exclude_recent_s: float = typer.Option(
        30.0, "--exclude-recent-s", help="Skip the folder's own places newer than t - this."
    ),
    verify: bool = typer.Option(False, "--verify", help="GICP-verify and re-rank the k places."),
    topic: list[str] = typer.Option([], "--topic", help="Bags: LiDAR topic(s)."),
    token: str | None = TOKEN_OPTION,
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar."),
) -> None:
    """Query the database with every scan of a folder (time order); matches go to --json. A bag is
    prepared into <db>_prepared/ first; each of its LiDAR folders queries in turn.

    A folder that is itself in the database does not match its own last --exclude-recent-s
    seconds (loop closure within a drive). OUT.json = {"database", "method", "queries": [{"row",
    "path", "stamp_s", "matches": [{"id", "sequence", "stamp_s", "distance", "score",
    "relative_pose" (4x4 T_candidate_query or null), "robot", "sensor"}]}]}. A URL queries a
    running `helios serve` (--token).

    Examples:\n
      helios places query map.sqlite data/test/Town02-Velodyne --json town02.json\n
      helios places query map.sqlite data/test/Town01-Ouster -k 10 --verify --json loops.json
    """
    from tqdm import tqdm

    from helios_lpr.io import load_scan

    check_output(json_out)  # before any query runs
    try:
        if k < 1:
            raise ValueError(f"-k must be >= 1, got {k}")
        if math.isnan(exclude_recent_s) or exclude_recent_s < 0:
            raise ValueError(f"--exclude-recent-s must be >= 0 seconds, got {exclude_recent_s}")
        results = []
        with _open(database, method=None, readonly=True, token=token) as db:
            folders = _bag_folders(database, [folder], topic)
            scans = [(f.name, item) for f in folders for item in _scans(f)]
            for name, (row, path, stamp_s, _) in tqdm(
                scans, desc="query", unit="scan", disable=not progress
            ):
                matches = db.query(
                    load_scan(path, "benchmark"),
                    k=k,
                    exclude_recent_s=exclude_recent_s,
                    sequence=name,
                    verify=verify,
                    stamp_s=stamp_s,
                )
                results.append(
                    {
                        "row": row,
                        "path": str(path),
                        "stamp_s": stamp_s,
                        "matches": [_match_json(m) for m in matches],
                    }
                )
            identity = db.method.identity
        _write_json(json_out, {"database": str(database), "method": identity, "queries": results})
        typer.echo(f"wrote {json_out} ({len(results)} queries, k = {k})")
    except (ValueError, OSError) as exc:
        fail(str(exc))
