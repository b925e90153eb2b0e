"""`helios export`: the network's dense core as ONNX (docs/EXPORT.md)."""

from __future__ import annotations

from pathlib import Path

import typer

from helios_lpr.cli.app import app, check_output, fail


def _network(model: str | None, weights: str | None, checkpoint: Path | None):
    """(model, registry name, overrides) from --model [--weights] or --checkpoint."""
    if (checkpoint is None) == (model is None):
        raise ValueError("give --model NAME [--weights W] or --checkpoint FILE, not both")
    if checkpoint is not None:
        from helios_lpr.model.checkpoint import checkpoint_in, load_model, read_checkpoint

        file = checkpoint_in(checkpoint)
        _, config, _ = read_checkpoint(file)
        return load_model(file), config.model.name, dict(config.model.overrides)
    from helios_lpr.model import build_model
    from helios_lpr.model.weights import weights_overrides

    overrides = weights_overrides(model, weights, {}) if weights is not None else {}
    return build_model(model, weights=weights).eval(), model, overrides


@app.command("export")
def export_cmd(
    out: Path = typer.Option(..., "--out", help="ONNX file to write (core.onnx)."),
    model: str | None = typer.Option(None, "--model", help="Registry name (helios, helios-s)."),
    weights: str | None = typer.Option(
        None, "--weights", help="With --model: simhelipr or a weights / checkpoint file."
    ),
    checkpoint: Path | None = typer.Option(
        None, "--checkpoint", help="A checkpoint (.safetensors) or a run folder."
    ),
) -> None:
    """Write the dense core of a HeLiOS network (features -> descriptor, every map an input) as
    ONNX; `helios_lpr.deploy.OnnxDescriber` runs it with onnxruntime. Needs the onnx extra.

    Examples:\n
      helios export --model helios-s --weights simhelipr --out helios_s.onnx\n
      helios export --checkpoint converted.safetensors --out helios.onnx
    """
    if weights is not None and model is None:
        fail("--weights goes with --model")
    check_output(out)
    try:
        from helios_lpr.deploy import export_model

        net, name, overrides = _network(model, weights, checkpoint)
        path = export_model(net, name, overrides, out)
    except ModuleNotFoundError as exc:
        fail(f"helios export needs the onnx extra (pip install 'helios-lpr[onnx]'): {exc}")
    except ValueError as exc:
        fail(str(exc))
    typer.echo(f"wrote {path} ({name}, {path.stat().st_size / 1e6:.1f} MB)")
