"""bf16 autocast where the hardware runs it fast: CUDA with bf16, CPUs with AMX.

``amp`` settings (``train.amp``, ``describe(amp=...)``, ``helios describe --amp``):
- ``"auto"``: on for CUDA devices with bf16 and for CPUs whose flags show AMX (``amx_bf16``); off
  elsewhere. A CPU without bf16 instructions emulates bf16 and gets slower; one with
  ``avx512_bf16`` but no AMX (a 2-core AMD EPYC here) ran the HeLiOS forward 0.87-0.90x as fast in
  bf16 as in fp32 on 2 threads and 1.01x on one (docs/BENCHMARKS.md), so it stays in fp32;
- ``"on"``: bf16 autocast on any device; ``"off"``: fp32.
Here ``True`` / ``False`` mean ``"on"`` / ``"off"``; ``train.amp`` reads an old boolean as
``"auto"`` / ``"off"`` (config.py) and needs a quoted ``"on"``, since YAML reads a bare on as true.
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Iterator
from pathlib import Path

import torch

AMP_SETTINGS = ("auto", "on", "off")
# CPU flags (as /proc/cpuinfo names them) of bf16 matrix units fast enough for "auto" (AMX; not
# avx512_bf16's dot products alone, measured no faster than fp32 for this network).
_BF16_CPU_FLAGS = ("amx_bf16",)


def normalize_amp(setting: str | bool) -> str:
    """``"auto" | "on" | "off"`` (booleans map to on / off); anything else raises."""
    if isinstance(setting, bool):
        return "on" if setting else "off"
    if setting not in AMP_SETTINGS:
        raise ValueError(
            f"amp must be one of {', '.join(AMP_SETTINGS)} (or a boolean), got {setting!r}"
        )
    return setting


def _cpuinfo_flags(path: Path = Path("/proc/cpuinfo")) -> set[str]:
    """The first processor's flags in /proc/cpuinfo (empty where the file does not exist)."""
    try:
        text = path.read_text()
    except OSError:
        return set()
    for line in text.splitlines():
        if line.startswith("flags"):
            return set(line.split(":", 1)[1].split())
    return set()


@functools.cache
def cpu_has_native_bf16() -> bool:
    """True if this CPU has AMX (torch's own query, else the amx_bf16 flag of /proc/cpuinfo)."""
    query = getattr(torch.cpu, "_is_amx_tile_supported", None)
    if callable(query):
        return bool(query())
    return bool(_cpuinfo_flags() & set(_BF16_CPU_FLAGS))


def amp_enabled(setting: str | bool, device: torch.device | str) -> bool:
    """Whether bf16 autocast runs for ``setting`` on ``device`` (see the module docstring)."""
    setting = normalize_amp(setting)
    if setting != "auto":
        return setting == "on"
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    if device.type == "cpu":
        return cpu_has_native_bf16()
    return False


@contextlib.contextmanager
def bf16_autocast(device: torch.device | str, enabled: bool) -> Iterator[None]:
    """``torch.autocast(device type, bfloat16)`` when ``enabled``, else nothing."""
    if not enabled:
        yield
        return
    with torch.autocast(torch.device(device).type, dtype=torch.bfloat16):
        yield
