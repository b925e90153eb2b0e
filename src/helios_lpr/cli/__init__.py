"""`helios` command line. One module per command; heavy imports stay inside commands."""

from __future__ import annotations

from helios_lpr.cli import (  # noqa: F401  (importing registers the commands)
    ablate_cmd,
    config_cmd,
    convert_cmd,
    demo_cmd,
    describe_cmd,
    evaluate_cmd,
    export_cmd,
    loops_cmd,
    mine_cmd,
    overlap_cmd,
    places_cmd,
    prepare_cmd,
    realism_cmd,
    serve_cmd,
    simulate_cmd,
    train_cmd,
)
from helios_lpr.cli.app import app


def main() -> None:
    app()


__all__ = ["app", "main"]
