"""`helios describe`: global descriptors for scan files, saved to an .npz."""

from __future__ import annotations

from pathlib import Path

import typer

from helios_lpr.cli.app import app, fail
from helios_lpr.cli.options import device_option, device_or_fail


def _load_model(spec: str, device, weights: str | None = None):
    """A checkpoint (file, or run folder with best/last.safetensors) or a model name (with
    ``weights``: "simhelipr" or a weights .safetensors file)."""
    path = Path(spec)
    if path.exists():
        if weights is not None:
            raise ValueError(f"--weights goes with a model name, not with the checkpoint {spec}")
        if path.is_dir():
            found = [
                path / n for n in ("best.safetensors", "last.safetensors") if (path / n).is_file()
            ]
            if not found:
                raise ValueError(f"{path}: no best.safetensors or last.safetensors in this folder")
            path = found[0]
        from helios_lpr.model.checkpoint import load_model

        return load_model(path, device=device), str(path), False
    from helios_lpr.model import build_model, list_models

    if spec not in list_models():
        raise ValueError(
            f"--model {spec!r} is neither an existing checkpoint nor a model name "
            f"({', '.join(list_models())})"
        )
    if weights is not None:
        label = f"{spec} ({Path(weights).stem if weights != 'simhelipr' else weights})"
        return build_model(spec, weights=weights).to(device), label, False
    return build_model(spec).to(device), spec, True


@app.command("describe")
def describe_cmd(
    files: list[Path] = typer.Argument(..., help="Scan files to describe.", show_default=False),
    model: str = typer.Option(
        "helios-s", "--model", help="Checkpoint (.safetensors or run folder) or a model name."
    ),
    fmt: str = typer.Option(
        "benchmark", "--fmt", help="Scan format for load_scan: benchmark, avia, aeva, kitti, ..."
    ),
    out: Path = typer.Option(Path("descriptors.npz"), "--out", help="Output .npz file."),
    batch_size: int = typer.Option(16, "--batch-size", min=1, help="Scans per forward pass."),
    device: str = device_option(),
    conv_backend: str = typer.Option(
        "torch", "--conv-backend", help="Sparse convolutions: torch, or spconv (CUDA + [gpu])."
    ),
    preprocess: bool = typer.Option(
        True,
        "--preprocess/--no-preprocess",
        help="Benchmark preprocessing (crop 100 m, 8192 points); ready scans pass unchanged.",
    ),
    seed: int = typer.Option(
        0, "--seed", help="Seed of the padding draw for clouds under 8192 points."
    ),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar."),
    weights: str | None = typer.Option(
        None,
        "--weights",
        help="With a model name: simhelipr (the weights shipped in the package) or a .safetensors "
        "weights file (helios_lpr.model.checkpoint.export_weights).",
    ),
    voxel_search: str = typer.Option(
        "linear",
        "--voxel-search",
        help="Voxel-size search of the preprocessing: linear (the toolbox's walk) or bisect "
        "(faster, as helios prepare; the same output on the real samples).",
    ),
    amp: str = typer.Option(
        "auto",
        "--amp",
        help="bf16 autocast: auto (CUDA with bf16, CPUs with AMX), on, off.",
    ),
) -> None:
    """Compute one global descriptor per scan and write them to an .npz.

    The file holds `descriptors` (N, D) float32, `paths` (N,) and `model`. Scans are read with
    `load_scan(path, fmt)` (metres) and preprocessed as the benchmark does. `helios evaluate
    --descriptors` reads it when the files cover whole `<Folder>/LiDAR/` folders of the place.

    Examples:\n
      helios describe data/test/Roundabout01-Aeva/LiDAR/*.bin --model runs/helios-s\n
      helios describe scan.bin --fmt kitti --model helios --out kitti_desc.npz\n
      helios describe a.bin b.bin --fmt avia --model runs/latest --device cuda --batch-size 64\n
      helios describe data/test/Town*/LiDAR/*.bin --model runs/helios-s --out town.npz;
      helios evaluate data/test --place Town --descriptors town.npz\n
      helios describe scans/*.bin --model helios-s --weights simhelipr --amp off\n
      helios describe raw/*.bin --fmt aeva --model helios-s --voxel-search bisect
    """
    import numpy as np

    from helios_lpr import describe
    from helios_lpr.devices import apply_conv_backend
    from helios_lpr.io import ScanFormatError, load_scan
    from helios_lpr.model.fuse import fused_if_helios

    torch_device = device_or_fail(device)
    try:
        if amp not in ("auto", "on", "off"):
            raise ValueError(f"--amp must be auto, on or off, got {amp!r}")
        if voxel_search not in ("linear", "bisect"):
            raise ValueError(f"--voxel-search must be linear or bisect, got {voxel_search!r}")
        net, label, untrained = _load_model(model, torch_device, weights)
        net = fused_if_helios(net)  # BN, lateral and top convs folded (model/fuse.py)
        apply_conv_backend(net, conv_backend, torch_device)
    except (ValueError, OSError) as exc:
        fail(str(exc))
    if untrained:
        typer.secho(
            f"note: {label} has random (untrained) weights", fg=typer.colors.YELLOW, err=True
        )
    scans = []
    for path in files:
        try:
            scans.append(load_scan(path, fmt))
        except ScanFormatError as exc:  # its message starts with the file name
            fail(str(exc))
        except (ValueError, OSError) as exc:
            fail(f"{path}: {exc}")
    try:
        descriptors = describe(
            net,
            scans,
            batch_size=batch_size,
            device=torch_device,
            preprocess=preprocess,
            rng=np.random.default_rng(seed),
            progress=progress,
            sources=[str(p) for p in files],
            amp=amp,
            voxel_search=voxel_search,
        )
    except ValueError as exc:
        fail(str(exc))
    try:
        _save(out, descriptors, [str(p) for p in files], label)
    except OSError as exc:
        fail(f"{out}: cannot write ({exc})")
    typer.echo(f"wrote {descriptors.shape[0]} x {descriptors.shape[1]} descriptors to {out}")


def _save(out: Path, descriptors, paths: list[str], label: str) -> None:
    """Write the .npz atomically (a temporary name in the same folder, then os.replace)."""
    import numpy as np

    from helios_lpr.atomic import atomic_path

    with atomic_path(out) as tmp, tmp.open("wb") as buffer:  # a handle: savez adds no suffix
        np.savez(buffer, descriptors=descriptors, paths=np.array(paths, dtype=str), model=label)
