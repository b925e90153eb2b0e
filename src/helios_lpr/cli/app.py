"""The Typer application object shared by the command modules (the CLI is the composition root)."""

from __future__ import annotations

import typer

app = typer.Typer(
    name="helios",
    help=(
        "HeLiOS heterogeneous LiDAR place recognition.\n\n"
        "Start with `helios demo` (simulate, overlap, train, evaluate, report on CPU)."
    ),
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)


def fail(message: str, code: int = 2) -> None:
    """Print an error for the user and exit (only the CLI exits; libraries raise)."""
    typer.secho(f"error: {message}", fg=typer.colors.RED, err=True)
    raise typer.Exit(code)
