"""Loop closures of recordings (`helios loops`): each scan of each benchmark folder, in time order,
queries the place database (k candidates, GICP-verified, its own last `exclude_recent_s` seconds
left out), then is added to it. The best candidate is a closure, verified when its fitness reaches
`min_fitness` and rejected otherwise.

Outputs, by file suffix (`write_closures`):
- `.csv`: query and match sequence and stamp (ns), fitness, verified, the 4x4 relative pose
  `T_match_query` row-major (maps query-frame points into the match's sensor frame);
- `.g2o`: `VERTEX_SE3:QUAT` for every scan (identity, listed in a leading `#` comment, for a scan
  without a pose), `EDGE_SE3:QUAT match query` (the query's pose in the match's frame) with the
  information matrix scaled by the fitness; verified only;
- `.mcap`, `.db3` (a ROS 2 bag folder) or `.bag` (ROS 1): `pose_graph_tools_msgs/PoseGraphEdge` on
  `/loop_closures` (type LOOPCLOSE or REJECTED_LOOPCLOSE; keys = vertex ids of the g2o file),
  registered from its .msg text, and LIO-SAM's `std_msgs/Float64MultiArray` `[t_cur, t_prev]` (s)
  on `/lio_loop/loop_closure_detection` for the verified ones.

Pictures: `plot_closures` (PNG: trajectories, verified edges green, rejected red) and
`write_loops_report` (an HTML page with the counts, that picture embedded and the closure list).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

SUFFIXES = (".csv", ".g2o", ".mcap", ".db3", ".bag")
POSE_GRAPH_EDGE_MSG = """int32 ODOM = 0
int32 LOOPCLOSE = 1
int32 LANDMARK = 2
int32 REJECTED_LOOPCLOSE = 3
std_msgs/Header header
uint64 key_from
uint64 key_to
uint8 robot_from
uint8 robot_to
int32 type
geometry_msgs/Pose pose
float64[36] covariance
"""
LOOPCLOSE, REJECTED_LOOPCLOSE = 1, 3
LIO_SAM_TOPIC = "/lio_loop/loop_closure_detection"
TRACK_GAP_NS = 60_000_000_000  # a pause this long between two scans breaks the drawn track
TRACK_COLORS = ("tab:blue", "tab:orange", "tab:purple", "tab:brown", "tab:gray", "tab:cyan")


@dataclass(frozen=True)
class Closure:
    """The best verified candidate of one query scan."""

    query_sequence: str
    query_stamp_ns: int
    match_sequence: str
    match_stamp_ns: int
    fitness: float
    verified: bool
    relative_pose: np.ndarray  # (4, 4) T_match_query


@dataclass
class LoopResult:
    closures: list[Closure]
    vertices: dict[tuple[str, int], tuple[int, np.ndarray | None]]  # (seq, ns) -> (id, pose)


def find_loops(
    db,
    folders: Sequence[str | Path],
    k: int = 5,
    exclude_recent_s: float = 30.0,
    min_fitness: float = 0.5,
    tick: Callable[[int], None] | None = None,
) -> LoopResult:
    """Query then add every scan of `folders` (each in time order, folders in the order given)."""
    from helios_lpr.io import load_scan, load_sequence

    closures, vertices = [], {}
    # (sequence, stamp_s as stored) -> ns; places of earlier runs only have the float stamp
    stamps_ns = {(s, t): round(t * 1e9) for s, t in db.known_stamps()}
    for folder in folders:
        sequence = load_sequence(folder)
        name = Path(folder).name
        for row in np.argsort(sequence.timestamps_ns, kind="stable"):
            stamp_ns = int(sequence.timestamps_ns[row])
            pose = None if sequence.poses is None else sequence.poses[row]
            scan = load_scan(sequence.scan_paths[row], "benchmark")
            matches = db.query(scan, k, exclude_recent_s, name, verify=True, stamp_s=stamp_ns / 1e9)
            if matches and matches[0].relative_pose is not None:
                best = matches[0]
                match_ns = stamps_ns.get((best.sequence, best.stamp_s), round(best.stamp_s * 1e9))
                if (best.sequence, int(match_ns)) not in vertices:  # a place of an earlier run
                    vertices[(best.sequence, int(match_ns))] = (len(vertices), best.pose)
                closures.append(
                    Closure(name, stamp_ns, best.sequence, int(match_ns), float(best.score),
                            float(best.score) >= min_fitness, np.asarray(best.relative_pose))
                )  # fmt: skip
            db.add(scan, stamp_ns / 1e9, name, pose)
            stamps_ns[(name, stamp_ns / 1e9)] = stamp_ns
            vertices[(name, stamp_ns)] = (len(vertices), pose)
            if tick is not None:
                tick(1)
    return LoopResult(closures, vertices)


def write_closures(result: LoopResult, path: str | Path) -> Path:
    """Write `result` in the format of `path`'s suffix (module docstring); atomic for files."""
    path = Path(path)
    writers = {".csv": _write_csv, ".g2o": _write_g2o}
    if path.suffix in writers:
        from helios_lpr.atomic import write_text

        return write_text(path, writers[path.suffix](result))
    if path.suffix in (".mcap", ".db3", ".bag"):
        return _write_bag(result, path)
    raise ValueError(f"{path}: unknown closure format; use one of {', '.join(SUFFIXES)}")


def _write_csv(result: LoopResult) -> str:
    header = ["query_sequence", "query_stamp_ns", "match_sequence", "match_stamp_ns", "fitness",
              "verified"] + [f"t{r}{c}" for r in range(4) for c in range(4)]  # fmt: skip
    lines = [",".join(header)]
    for c in result.closures:
        values = [c.query_sequence, str(c.query_stamp_ns), c.match_sequence, str(c.match_stamp_ns),
                  f"{c.fitness:.6f}", str(int(c.verified))]  # fmt: skip
        lines.append(",".join(values + [repr(float(v)) for v in c.relative_pose.reshape(-1)]))
    return "\n".join(lines) + "\n"


def _xyzquat(pose: np.ndarray) -> str:
    from helios_lpr.geometry import pose_to_xyzquat

    return " ".join(repr(float(v)) for v in pose_to_xyzquat(np.asarray(pose)[None])[0])


def _write_g2o(result: LoopResult) -> str:
    lines, unknown = [], []
    for (_, _), (vertex, pose) in result.vertices.items():
        if pose is None:  # every edge must name a vertex: identity, flagged, for a scan without
            unknown.append(vertex)  # a pose (the robot's own graph holds the real estimate)
        lines.append(f"VERTEX_SE3:QUAT {vertex} {_xyzquat(np.eye(4) if pose is None else pose)}")
    if unknown:
        lines.insert(0, f"# {len(unknown)} vertices without a pose (identity initial estimate): "
                     + " ".join(map(str, unknown)))
    for c in result.closures:
        if not c.verified:
            continue
        info = _information(c.fitness)
        i = result.vertices[(c.match_sequence, c.match_stamp_ns)][0]
        j = result.vertices[(c.query_sequence, c.query_stamp_ns)][0]
        lines.append(f"EDGE_SE3:QUAT {i} {j} {_xyzquat(c.relative_pose)} {info}")
    return "\n".join(lines) + "\n"


def _information(fitness: float) -> str:
    """Upper triangle of a diagonal 6x6 information matrix (translation, then rotation)."""
    diagonal = [100.0 * fitness] * 3 + [400.0 * fitness] * 3
    values = [diagonal[r] if r == c else 0.0 for r in range(6) for c in range(r, 6)]
    return " ".join(f"{v:g}" for v in values)


def read_closures_csv(path: str | Path) -> list[Closure]:
    """Read back a closures CSV (`write_closures`); ValueError naming the file and the line."""
    import csv

    path = Path(path)
    closures = []
    with path.open(newline="") as handle:
        reader = csv.DictReader(handle)
        for line, row in enumerate(reader, start=2):
            try:
                pose = np.array([float(row[f"t{r}{c}"]) for r in range(4) for c in range(4)])
                closures.append(Closure(
                    row["query_sequence"], int(row["query_stamp_ns"]), row["match_sequence"],
                    int(row["match_stamp_ns"]), float(row["fitness"]), row["verified"] == "1",
                    pose.reshape(4, 4),
                ))  # fmt: skip
            except (KeyError, TypeError, ValueError) as exc:
                raise ValueError(f"{path}: line {line}: not a closure row ({exc})") from None
    return closures


def read_g2o(
    path: str | Path,
) -> tuple[dict[int, np.ndarray], list[tuple[int, int, np.ndarray, np.ndarray]]]:
    """Read back a g2o file of `write_closures`: ({vertex id: (4, 4) pose}, [(from, to, (4, 4)
    relative pose, (6, 6) information)]); ValueError naming the file and the line."""
    from helios_lpr.geometry import pose_from_xyzquat

    path = Path(path)
    vertices, edges = {}, []
    upper = np.triu_indices(6)
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        fields = line.split()
        if fields and fields[0].startswith("#"):  # a comment, as g2o's own reader skips it
            continue
        try:
            if fields and fields[0] == "VERTEX_SE3:QUAT" and len(fields) == 9:
                vertices[int(fields[1])] = pose_from_xyzquat(np.array(fields[2:], float))
            elif fields and fields[0] == "EDGE_SE3:QUAT" and len(fields) == 31:
                information = np.zeros((6, 6))
                information[upper] = np.array(fields[10:], float)
                information = information + np.triu(information, 1).T
                pose = pose_from_xyzquat(np.array(fields[3:10], float))
                edges.append((int(fields[1]), int(fields[2]), pose, information))
            elif fields:
                raise ValueError(f"{fields[0]} with {len(fields)} fields")
        except ValueError as exc:
            message = f"{path}: line {number}: not a g2o SE3 vertex or edge ({exc})"
            raise ValueError(message) from None
    for i, j, _, _ in edges:
        if i not in vertices or j not in vertices:
            raise ValueError(f"{path}: edge {i} {j} names a vertex the file does not have")
    return vertices, edges


def _write_bag(result: LoopResult, path: Path) -> Path:
    from helios_lpr.io.bag_writer import BagWriter

    storage = {".bag": "ros1", ".db3": "sqlite3", ".mcap": "mcap"}[path.suffix]
    with BagWriter(path, storage) as bag:
        name = "pose_graph_tools_msgs/msg/PoseGraphEdge"
        bag.register(POSE_GRAPH_EDGE_MSG, name)
        types = bag.store.types
        for c in result.closures:
            i = result.vertices.get((c.match_sequence, c.match_stamp_ns), (0, None))[0]
            j = result.vertices[(c.query_sequence, c.query_stamp_ns)][0]
            edge = types[name](
                header=bag.header(c.query_stamp_ns, c.match_sequence),
                key_from=i, key_to=j, robot_from=0, robot_to=0,
                type=LOOPCLOSE if c.verified else REJECTED_LOOPCLOSE,
                pose=bag.geometry_pose(c.relative_pose), covariance=np.zeros(36),
            )  # fmt: skip
            bag.write_message("/loop_closures", name, c.query_stamp_ns, edge)
            if c.verified:
                array = _float64_array(types, [c.query_stamp_ns / 1e9, c.match_stamp_ns / 1e9])
                kind = "std_msgs/msg/Float64MultiArray"
                bag.write_message(LIO_SAM_TOPIC, kind, c.query_stamp_ns, array)
    return path


def _float64_array(types, values: list[float]):
    layout = types["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0)
    return types["std_msgs/msg/Float64MultiArray"](layout=layout, data=np.array(values))


def plot_closures(result: LoopResult, path: str | Path) -> Path:
    """PNG: the scans' x/y positions (poses of the folders) and the closure edges, verified in
    green and rejected in red."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from helios_lpr.atomic import atomic_path

    positions = {key: pose[:2, 3] for key, (_, pose) in result.vertices.items() if pose is not None}
    figure, axes = plt.subplots(figsize=(7, 7))
    by_sequence: dict[str, list[tuple[int, np.ndarray]]] = {}
    for (sequence, stamp_ns), xy in positions.items():
        by_sequence.setdefault(sequence, []).append((stamp_ns, xy))
    for index, (sequence, items) in enumerate(by_sequence.items()):
        items.sort(key=lambda item: item[0])
        stamps = np.array([stamp for stamp, _ in items], np.int64)
        track = np.stack([xy for _, xy in items])
        color = TRACK_COLORS[index % len(TRACK_COLORS)]  # never the edges' green or red
        # a recording of several sessions (one bag): no line across the pauses between them
        cuts = np.flatnonzero(np.diff(stamps) > TRACK_GAP_NS) + 1
        for part, piece in enumerate(np.split(track, cuts)):
            axes.plot(piece[:, 0], piece[:, 1], ".-", color=color, markersize=2, linewidth=0.8,
                      label=sequence if part == 0 else None)  # fmt: skip
    for closure in result.closures:
        a = positions.get((closure.query_sequence, closure.query_stamp_ns))
        b = positions.get((closure.match_sequence, closure.match_stamp_ns))
        if a is not None and b is not None:
            color = "tab:green" if closure.verified else "tab:red"
            axes.plot([a[0], b[0]], [a[1], b[1]], color=color, linewidth=0.7, alpha=0.8)
    axes.set_aspect("equal")
    axes.set_xlabel("x (m)")
    axes.set_ylabel("y (m)")
    axes.set_title("loop closures: verified (green), rejected (red)")
    axes.legend(fontsize=7)
    with atomic_path(path) as tmp:
        figure.savefig(tmp, dpi=120)
    plt.close(figure)
    return Path(path)


def write_loops_report(
    result: LoopResult,
    out_dir: str | Path,
    title: str = "HeLiOS loop closures",
    notes: dict | None = None,
    max_rows: int = 500,
) -> Path:
    """A self-contained HTML page `out_dir/report.html` (the picture embedded as base64): counts
    per query sequence, the closure picture (`plot_closures`, also kept as `closures.png`), and the
    closures themselves (the first `max_rows`, in query order). Returns the page's path."""
    import html
    import json

    from helios_lpr.atomic import write_text
    from helios_lpr.evaluation.report import REPORT_CSS, html_img, html_table

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    picture = plot_closures(result, out / "closures.png")
    scans: dict[str, int] = {}
    for sequence, _ in result.vertices:
        scans[sequence] = scans.get(sequence, 0) + 1
    counts = []
    for sequence, count in scans.items():
        mine = [c for c in result.closures if c.query_sequence == sequence]
        verified = sum(c.verified for c in mine)
        counts.append([sequence, count, len(mine), verified, len(mine) - verified])
    verified = sum(c.verified for c in result.closures)
    counts.append(["all", len(result.vertices), len(result.closures), verified,
                   len(result.closures) - verified])  # fmt: skip
    rows = [
        [c.query_sequence, c.query_stamp_ns, c.match_sequence, c.match_stamp_ns,
         f"{c.fitness:.3f}", "verified" if c.verified else "rejected",
         f"{float(np.linalg.norm(c.relative_pose[:3, 3])):.2f}"]
        for c in result.closures[:max_rows]
    ]  # fmt: skip
    parts = [
        f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
        f"<style>{REPORT_CSS}</style></head><body><h1>{html.escape(title)}</h1>",
        "<h2>Counts</h2>",
        html_table(["query sequence", "scans", "closures", "verified", "rejected"], counts),
        "<h2>Trajectories and closure edges: verified (green), rejected (red)</h2>",
        html_img(picture),
        f"<h2>Closures ({len(result.closures)}"
        + (f", the first {max_rows} shown" if len(result.closures) > max_rows else "")
        + ")</h2>",
        html_table(
            [
                "query",
                "query stamp ns",
                "match",
                "match stamp ns",
                "fitness",
                "",
                "|t| m (T_match_query)",
            ],
            rows,
        ),  # fmt: skip
    ]
    if notes:
        parts.append("<h2>Notes</h2><pre>" + html.escape(json.dumps(notes, indent=1)) + "</pre>")
    parts.append("</body></html>")
    return write_text(out / "report.html", "\n".join(parts) + "\n")
