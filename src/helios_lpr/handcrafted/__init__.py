"""Handcrafted place descriptors (numpy only; they take scans in metres).

``METHODS`` maps a ``--method`` name to a ready instance: ``solid`` (R-SOLID with the wrap-around
bug fixed), ``solid_faithful`` (the benchmark's behaviour) and ``scancontext`` (with its own
``search``).
"""

from __future__ import annotations

from helios_lpr.handcrafted.base import HandcraftedMethod
from helios_lpr.handcrafted.scancontext import ScanContext
from helios_lpr.handcrafted.solid import Solid

METHODS: dict[str, HandcraftedMethod] = {
    "solid": Solid(),
    "solid_faithful": Solid(name="solid_faithful", wrap_below_fov=True),
    "scancontext": ScanContext(),
}

__all__ = ["METHODS", "HandcraftedMethod", "ScanContext", "Solid"]
