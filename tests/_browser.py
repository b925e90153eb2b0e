"""Headless Chromium for the browser tests (the HTML report, the places map page).

Without a browser the tests skip, except where HELIOS_REQUIRE_BROWSER=1 (CI: .ci/run installs
the Debian package first), where they fail: a browser test never silently skips in CI.
"""

from __future__ import annotations

import os
import shutil
import struct
import subprocess
import zlib
from pathlib import Path

import pytest

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def needs_chromium() -> pytest.MarkDecorator:
    """A module mark: skip without Chromium, unless CI requires it (then the tests fail)."""
    required = os.environ.get("HELIOS_REQUIRE_BROWSER") == "1"
    return pytest.mark.skipif(CHROMIUM is None and not required, reason="chromium is not installed")


def chromium(args: list[str], profile: Path, timeout_s: float = 60.0):
    assert CHROMIUM is not None, "HELIOS_REQUIRE_BROWSER=1 but chromium is not installed"
    command = [
        CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync",
        f"--user-data-dir={profile}", *args,
    ]  # fmt: skip
    return subprocess.run(command, capture_output=True, text=True, timeout=timeout_s, check=False)


def png_size_and_colours(path: Path) -> tuple[tuple[int, int], int]:
    """(width, height) and the number of distinct byte values in the decoded image data of a PNG."""
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", f"{path} is not a PNG"
    width, height = struct.unpack(">II", data[16:24])
    chunks, pos = [], 8
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos : pos + 4])
        kind = data[pos + 4 : pos + 8]
        if kind == b"IDAT":
            chunks.append(data[pos + 8 : pos + 8 + length])
        pos += 12 + length
    raw = zlib.decompress(b"".join(chunks))
    return (width, height), len(set(raw))
