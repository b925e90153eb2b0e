"""Report of one or several methods: metrics.json, a Table I Markdown table, Recall@N and PR
plots, a trajectory map of correct / wrong top-1 retrievals, and a self-contained HTML page (PNGs
embedded as base64).

Plots use matplotlib's object API (`Figure`, Agg canvas): no global backend or pyplot state.
"""

from __future__ import annotations

import base64
import html
import json
import shutil
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from helios_lpr.atomic import atomic_path, write_text
from helios_lpr.evaluation.protocol import EvaluationResult
from helios_lpr.types import Location, Sequence

WIDTH_NAMES = ("Narrow", "Wide")
UNTRAINED_SUFFIX = " (untrained)"  # "<method> (untrained)" is the untrained reference of <method>
TABLE_CAPTION = (
    "Cells: AR@1/AR@5 (average recall at 1 and at 5, as in Table I); "
    "N = Narrow (Aeva + Avia) queries, W = Wide (Ouster + Velodyne) queries."
)


def _as_methods(
    results: EvaluationResult | Mapping[str, EvaluationResult],
) -> dict[str, EvaluationResult]:
    if isinstance(results, EvaluationResult):
        return {results.method or "method": results}
    if not results:
        raise ValueError("write_report: no results given")
    return dict(results)


def _columns(methods: Mapping[str, EvaluationResult]) -> list[str]:
    """Group labels in first-seen order over all methods."""
    return list(dict.fromkeys(g for r in methods.values() for g in r.tables))


def _db_sensors(methods: Mapping[str, EvaluationResult]) -> list[str]:
    return list(dict.fromkeys(s for r in methods.values() for t in r.tables.values() for s in t))


def _fmt_ar(recall: list[float] | None) -> str:
    """``.700/.852``: AR@1/AR@5 as in Table I."""
    if recall is None:
        return "-"
    return "/".join(f"{v:.3f}".removeprefix("0") for v in (recall[0], recall[4]))


def table_rows(methods: Mapping[str, EvaluationResult]) -> tuple[list[str], list[list[str]]]:
    """Header and rows of the Table I layout: DB | Method | <group> N | <group> W | ..."""
    groups = _columns(methods)
    header = ["DB", "Method"] + [f"{g} {w[0]}" for g in groups for w in WIDTH_NAMES]
    rows = []
    for sensor in _db_sensors(methods):
        for name, result in methods.items():
            cells = []
            for g in groups:
                cell = result.tables.get(g, {}).get(sensor, {})
                cells += [_fmt_ar(cell.get(w)) for w in WIDTH_NAMES]
            rows.append([sensor, name, *cells])
    return header, rows


def mean_ar1(result: EvaluationResult, cells: set[tuple[str, str, str]]) -> float:
    """Mean AR@1 of ``result`` over ``cells`` ((group, database sensor, width) triples)."""
    return float(np.mean([result.tables[g][s][w][0] for g, s, w in sorted(cells)]))


def _filled_cells(result: EvaluationResult) -> set[tuple[str, str, str]]:
    return {
        (g, s, w)
        for g, table in result.tables.items()
        for s, cell in table.items()
        for w in WIDTH_NAMES
        if cell.get(w) is not None
    }


def below_reference_notes(methods: Mapping[str, EvaluationResult]) -> list[str]:
    """One warning per trained method whose mean AR@1 (over the cells both have) is below that of
    its untrained reference ``<method> (untrained)``: the training did not help (too short?)."""
    notes = []
    for name, result in methods.items():
        reference = methods.get(f"{name}{UNTRAINED_SUFFIX}")
        if reference is None or name.endswith(UNTRAINED_SUFFIX):
            continue
        cells = _filled_cells(result) & _filled_cells(reference)
        if not cells:
            continue
        trained, untrained = mean_ar1(result, cells), mean_ar1(reference, cells)
        if trained < untrained:
            notes.append(
                f"WARNING: {name} (mean AR@1 {trained:.3f}) is below its untrained reference "
                f"{name}{UNTRAINED_SUFFIX} ({untrained:.3f}): too short a training to help"
            )
    return notes


def table_markdown(results: EvaluationResult | Mapping[str, EvaluationResult]) -> str:
    """Markdown table in the layout of Table I (cells AR@1/AR@5; N = Narrow, W = Wide queries),
    followed by a warning line per trained method below its untrained reference."""
    methods = _as_methods(results)
    header, rows = table_rows(methods)
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    notes = below_reference_notes(methods)
    if notes:
        lines += ["", *notes]
    return "\n".join(lines) + "\n"


def metrics_dict(methods: Mapping[str, EvaluationResult]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, result in methods.items():
        summary: dict[str, Any] = {}
        for g, table in result.tables.items():
            for sensor, cell in table.items():
                for w in WIDTH_NAMES:
                    recall = cell.get(w)
                    pr = result.cell_pr(g, sensor, w)
                    summary.setdefault(g, {}).setdefault(sensor, {})[w] = {
                        "AR@1": None if recall is None else recall[0],
                        "AR@5": None if recall is None else recall[4],
                        "F1max": pr.f1_max if pr.thresholds.size else None,
                        "pairs": len(result.cells[g][sensor][w]),
                    }
        out[name] = {"summary": summary, **result.to_json(detail=True)}
    return out


# --------------------------------------------------------------------------------------------------
# Plots


def _figure(n_rows: int, n_cols: int, size: tuple[float, float]):
    from matplotlib.figure import Figure

    # Fixed margins instead of constrained layout: layout solving costs more than drawing here.
    fig = Figure(figsize=(size[0] * n_cols, size[1] * n_rows))
    fig.subplots_adjust(
        left=0.3 / n_cols,
        right=1 - 0.05 / n_cols,
        bottom=0.45 / (size[1] * n_rows),
        top=1 - 0.35 / (size[1] * n_rows),
        wspace=0.35,
        hspace=0.45,
    )
    axes = np.asarray(fig.subplots(n_rows, n_cols, squeeze=False))  # (R, C)
    return fig, axes


def _cells(methods: Mapping[str, EvaluationResult]) -> list[tuple[str, str, str]]:
    return [(g, s, w) for s in _db_sensors(methods) for g in _columns(methods) for w in WIDTH_NAMES]


def plot_recall(methods: Mapping[str, EvaluationResult], path: Path) -> Path:
    """Recall@N (N = 1..top_k) of every Table I cell, one line per method."""
    sensors, groups = _db_sensors(methods), _columns(methods)
    fig, axes = _figure(len(sensors), 2 * len(groups), (3.0, 2.6))
    for g, s, w in _cells(methods):
        ax = axes[sensors.index(s), 2 * groups.index(g) + WIDTH_NAMES.index(w)]
        for name, result in methods.items():
            recall = result.tables.get(g, {}).get(s, {}).get(w)
            if recall is not None:
                ax.plot(np.arange(1, len(recall) + 1), recall, marker=".", label=name)
        ax.set(title=f"DB {s} - {g} {w}", xlabel="N", ylabel="AR@N", ylim=(0, 1.02))
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7)
    _savefig(fig, path)
    return path


def plot_pr(methods: Mapping[str, EvaluationResult], path: Path) -> Path:
    """Precision-recall of every Table I cell (queries of its pairs pooled), F1max in the legend."""
    sensors, groups = _db_sensors(methods), _columns(methods)
    fig, axes = _figure(len(sensors), 2 * len(groups), (3.0, 2.6))
    for g, s, w in _cells(methods):
        ax = axes[sensors.index(s), 2 * groups.index(g) + WIDTH_NAMES.index(w)]
        for name, result in methods.items():
            if s not in result.tables.get(g, {}):
                continue
            pr = result.cell_pr(g, s, w)
            if pr.thresholds.size:
                ax.plot(pr.recall, pr.precision, label=f"{name} F1max {pr.f1_max:.3f}")
        ax.set(
            title=f"DB {s} - {g} {w}",
            xlabel="recall",
            ylabel="precision",
            xlim=(0, 1),
            ylim=(0, 1.02),
        )
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6)
    _savefig(fig, path)
    return path


def _sequences(locations: Location | Iterable[Location] | None) -> dict[str, Sequence]:
    if locations is None:
        return {}
    if isinstance(locations, Location):
        locations = [locations]
    return {s.name: s for loc in locations for s in loc.sequences}


def plot_trajectory_map(
    result: EvaluationResult, sequences: Mapping[str, Sequence], path: Path, title: str = ""
) -> Path | None:
    """Per database folder: its trajectory and every evaluated query of its Table I pairs, green
    when the top-1 retrieval is a true neighbour, red when not (grey: no true neighbour)."""
    panels = [
        (g, s, db)
        for g, t in result.tables.items()
        for s in t
        for db in {d for w in WIDTH_NAMES for d, _ in result.cells[g][s][w]}
    ]
    panels = [p for p in panels if p[2] in sequences]
    if not panels:
        return None
    fig, axes = _figure(1, len(panels), (4.0, 4.0))
    for ax, (g, s, db) in zip(axes[0], panels, strict=True):
        xy = sequences[db].positions_m
        ax.plot(xy[:, 0], xy[:, 1], color="0.6", lw=1.0, label=f"database {db}")
        pts = {True: [], False: [], None: []}
        for p in (result.pair(d, q) for w in WIDTH_NAMES for d, q in result.cells[g][s][w]):
            if p.query not in sequences:
                continue
            o = p.outcomes
            qxy = sequences[p.query].positions_m[o.query_index]
            pts[None].append(qxy[~o.has_true])
            pts[True].append(qxy[o.has_true & o.top1_correct])
            pts[False].append(qxy[o.has_true & ~o.top1_correct])
        for key, color, label in (
            (None, "0.85", "no true neighbour"),
            (True, "tab:green", "top-1 correct"),
            (False, "tab:red", "top-1 wrong"),
        ):
            if pts[key]:
                arr = np.concatenate(pts[key])
                ax.scatter(arr[:, 0], arr[:, 1], s=4, color=color, label=f"{label} ({len(arr)})")
        ax.set(title=f"{title} DB {db}", xlabel="x [m]", ylabel="y [m]", aspect="equal")
        ax.legend(fontsize=6, loc="best")
    _savefig(fig, path)
    return path


def _savefig(fig, path: Path) -> None:
    from helios_lpr.atomic import atomic_path

    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=90)


# --------------------------------------------------------------------------------------------------
# HTML


def html_table(header: list[str], rows: list[list[Any]]) -> str:
    """An escaped HTML table (the reports of evaluate and loops share it)."""
    head = "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
    body = "".join(
        "<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in r) + "</tr>" for r in rows
    )
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def html_img(path: Path | None) -> str:
    """A PNG embedded as a data URL, so the report is one self-contained file."""
    if path is None:
        return ""
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    return f'<img alt="{html.escape(path.name)}" src="data:image/png;base64,{data}">'


def _runtime_rows(runtime: Mapping[str, Any]) -> list[list[str]]:
    rows = []
    for name, rep in runtime.items():
        d = rep.to_dict() if hasattr(rep, "to_dict") else dict(rep)
        inf = (d.get("inference") or {}).get("median_ms")
        first = (d.get("inference") or {}).get("first_call_ms")
        ret = (d.get("retrieval_single") or {}).get("median_ms")
        total = d.get("total_ms")
        rows.append(
            [
                name,
                "-" if inf is None else f"{inf:.1f}",
                "-" if first is None else f"{first:.1f}",
                "-" if ret is None else f"{ret:.2f}",
                "-" if total is None else f"{total:.1f}",
                d.get("database_size", "-"),
                d.get("descriptor_dim", "-"),
            ]
        )
    return rows


REPORT_CSS = (
    "body{font-family:sans-serif;margin:2em;max-width:1400px}table{border-collapse:collapse;"
    "margin:1em 0}td,th{border:1px solid #bbb;padding:3px 8px;text-align:center}"
    "img{max-width:100%}"
)


def write_report(
    results: EvaluationResult | Mapping[str, EvaluationResult],
    out_dir: str | Path,
    location: Location | Iterable[Location] | None = None,
    extra: Mapping[str, Any] | None = None,
    runtime: Mapping[str, Any] | None = None,
    title: str = "HeLiOS evaluation",
    figures: Mapping[str, str | Path] | None = None,
) -> dict[str, Path]:
    """Write metrics.json, table.md, recall.png, pr.png, map_<method>.png and report.html.

    results: one EvaluationResult or {method: EvaluationResult} (one combined table).
    location: the Location(s) whose positions draw the trajectory maps (maps skipped without).
    extra: JSON-serialisable notes stored in metrics.json and shown in the page (config, seeds,
      ...).
    runtime: {method: RuntimeReport or its to_dict()} for the Table V runtime table.
    figures: {heading: PNG} drawn elsewhere (e.g. training curves), copied next to the page.
    """
    methods = _as_methods(results)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for stale in [*out.glob("map_*.png"), *out.glob("figure_*.png")]:  # of an earlier method set
        stale.unlink()
    files: dict[str, Path] = {}
    metrics = {"methods": metrics_dict(methods), "extra": dict(extra or {})}
    if runtime:
        metrics["runtime"] = {
            k: (v.to_dict() if hasattr(v, "to_dict") else dict(v)) for k, v in runtime.items()
        }
    files["metrics"] = out / "metrics.json"
    write_text(files["metrics"], json.dumps(metrics, indent=1, default=_json_default))
    files["table"] = out / "table.md"
    write_text(files["table"], table_markdown(methods))
    files["recall"] = plot_recall(methods, out / "recall.png")
    files["pr"] = plot_pr(methods, out / "pr.png")
    sequences = _sequences(location)
    maps = []
    for i, (name, result) in enumerate(methods.items()):
        path = plot_trajectory_map(
            result, sequences, out / f"map_{i}_{_slug(name)}.png", title=name
        )
        if path is not None:
            files[f"map:{name}"] = path
            maps.append((name, path))
    shown = []
    for i, (heading, source) in enumerate((figures or {}).items()):
        source = Path(source)
        if not source.is_file():
            raise ValueError(f"report figure {heading!r}: {source} does not exist")
        target = out / f"figure_{i}_{_slug(heading)}.png"
        with atomic_path(target) as tmp:
            shutil.copyfile(source, tmp)
        files[f"figure:{heading}"] = target
        shown.append((heading, target))
    files["html"] = out / "report.html"
    write_text(
        files["html"], _render_html(methods, maps, files, metrics, runtime, extra, title, shown)
    )
    return files


def _render_html(methods, maps, files, metrics, runtime, extra, title, figures=()) -> str:
    header, rows = table_rows(methods)
    f1_rows = []
    for name, m in metrics["methods"].items():
        for g, by_sensor in m["summary"].items():
            for s, by_width in by_sensor.items():
                f1_rows.append(
                    [name, g, s]
                    + [
                        "-" if by_width[w]["F1max"] is None else f"{by_width[w]['F1max']:.3f}"
                        for w in WIDTH_NAMES
                    ]
                )
    parts = [
        f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
        f"<style>{REPORT_CSS}</style></head><body><h1>{html.escape(title)}</h1>",
        "<h2>AR@1 / AR@5 (Table I layout; N = Aeva + Avia queries, W = Ouster + Velodyne)</h2>",
        html_table(header, rows),
        *(
            f"<p style='color:#b00;font-weight:bold'>{html.escape(note)}</p>"
            for note in below_reference_notes(methods)
        ),
        "<h2>F1max (top-1 distance threshold, queries of each cell pooled)</h2>",
        html_table(["Method", "Group", "DB", "Narrow", "Wide"], f1_rows),
    ]
    if runtime:
        parts += [
            "<h2>Runtime per scan (Table V split)</h2>",
            html_table(
                [
                    "Method",
                    "inference incl. preprocessing [ms] (median after warm-up)",
                    "first call [ms] (warm-up, not counted)",
                    "retrieval [ms]",
                    "total [ms]",
                    "database scans",
                    "dim",
                ],
                _runtime_rows(runtime),
            ),
        ]
    parts += [
        "<h2>Recall@N</h2>",
        html_img(files["recall"]),
        "<h2>Precision-recall</h2>",
        html_img(files["pr"]),
    ]
    for name, path in maps:
        parts += [f"<h2>Top-1 retrievals on the map: {html.escape(name)}</h2>", html_img(path)]
    for heading, path in figures:
        parts += [f"<h2>{html.escape(heading)}</h2>", html_img(path)]
    if extra:
        parts += [
            "<h2>Notes</h2><pre>"
            + html.escape(json.dumps(extra, indent=1, default=_json_default))
            + "</pre>"
        ]
    parts.append("</body></html>")
    return "\n".join(parts)


def _slug(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in name)


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "model_dump"):
        return obj.model_dump(mode="json")
    if hasattr(obj, "to_dict"):
        return obj.to_dict()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")
