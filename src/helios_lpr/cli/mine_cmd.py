"""`helios mine`: training tuples (positives, semi-positives, negatives) from overlaps."""

from __future__ import annotations

from pathlib import Path

import typer

from helios_lpr.cli.app import app, fail


@app.command("mine")
def mine_cmd(
    split_root: Path = typer.Argument(
        ..., help="Split folder (e.g. data/train) with the sequence folders."
    ),
    out: Path = typer.Option(..., "--out", help="PairIndex file to write (.npz)."),
    overlap: list[Path] = typer.Option(
        [],
        "--overlap",
        help="Overlap matrix per place (.npz or overlap_<Place>.txt); default "
        "SPLIT_ROOT/overlap_<Place>.npz.",
    ),
    distance: bool = typer.Option(
        False, "--distance", help="Distance-based tuples instead of overlaps."
    ),
    d_pos: float | None = typer.Option(
        None, "--d-pos", help="Distance mining: positives within (m)."
    ),
    d_neg: float | None = typer.Option(
        None, "--d-neg", help="Distance mining: negatives beyond (m)."
    ),
    config: Path | None = typer.Option(None, "--config", help="YAML config (section `mining`)."),
    set_: list[str] = typer.Option(
        [], "--set", help="Override, e.g. --set mining.positive_overlap=0.6"
    ),
) -> None:
    """Mine the training tuples of a split (one overlap matrix per place).

    Overlap-based (default): positive ov > 0.5, semi-positive 0 < ov <= 0.5, negative 0 (not self).

    Distance-based (--distance): positive within --d-pos, negative beyond --d-neg; the band between
    is stored as semi-positive with overlap mining.distance_band_overlap (0.25).

    Places are concatenated; pairs of different places are negatives.

    Examples:\n
      helios mine data/train --out data/train/tuples.npz\n
      helios mine data/train --overlap town.npz --overlap overlap_Bridge.txt --out tuples.npz\n
      helios mine data/train --distance --d-pos 10 --d-neg 50 --out tuples_distance.npz
    """
    from helios_lpr.config import load_config
    from helios_lpr.overlap.mining import mine_distance, mine_overlap

    if not distance and (d_pos is not None or d_neg is not None):
        fail("--d-pos/--d-neg need --distance")
    try:
        cfg = load_config(config, set_).mining
        if distance or cfg.kind == "distance":
            index = mine_distance(
                split_root,
                d_pos_m=d_pos if d_pos is not None else cfg.positive_distance_m,
                d_neg_m=d_neg if d_neg is not None else cfg.negative_distance_m,
                band_overlap=cfg.distance_band_overlap,
                positive_overlap=cfg.positive_overlap,
                negative_overlap=cfg.negative_overlap,
            )
        else:
            index = mine_overlap(
                split_root,
                overlap or None,
                cfg.positive_overlap,
                cfg.negative_overlap,
                progress=True,
            )
        index.save(out)
    except ValueError as exc:
        fail(str(exc))
    n = len(index)
    n_pos = sum(len(index.positives(i)[0]) for i in range(n))
    n_semi = sum(len(index.semi_positives(i)[0]) for i in range(n))
    typer.echo(
        f"{index.kind} tuples: {n} scans in {len(index.names)} folders, "
        f"{int(index.has_positive.sum())} with a positive; {n_pos / max(n, 1):.1f} positives and "
        f"{n_semi / max(n, 1):.1f} semi-positives per query"
    )
    typer.echo(f"wrote {out}")
