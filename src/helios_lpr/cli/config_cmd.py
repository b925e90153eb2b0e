"""`helios dump-config`, `helios info`, `helios --version`."""

from __future__ import annotations

from pathlib import Path

import typer

from helios_lpr import __version__
from helios_lpr.cli.app import app, fail


def _version(value: bool) -> None:
    if value:
        typer.echo(f"helios-lpr {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(
        False, "--version", callback=_version, is_eager=True, help="Print the version and exit."
    ),
) -> None:
    """HeLiOS heterogeneous LiDAR place recognition."""
    from helios_lpr.allocator import keep_freed_memory

    keep_freed_memory()  # freed buffers stay in the process: fewer page faults per scan


@app.command("dump-config")
def dump_config_cmd(
    config: Path | None = typer.Option(None, "--config", help="YAML file to start from."),
    set_: list[str] = typer.Option([], "--set", help="Override, e.g. --set train.lr=3e-4"),
) -> None:
    """Print the resolved configuration as YAML.

    Examples:\n
      helios dump-config > my.yaml\n
      helios dump-config --set train.epochs=2 --set model.name=helios
    """
    from helios_lpr.config import dump_config, load_config

    try:
        cfg = load_config(config, set_)
    except ValueError as exc:
        fail(str(exc))
    typer.echo(dump_config(cfg), nl=False)
