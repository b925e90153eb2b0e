"""keep_freed_memory: freed buffers stay in the process (fewer page faults), opt-out by env."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from helios_lpr import allocator

glibc_only = pytest.mark.skipif(
    not sys.platform.startswith("linux") or os.confstr("CS_GNU_LIBC_VERSION") is None,
    reason="mallopt is glibc's",
)

# A fresh process holds eight 12 MB buffers at once (a working set like a forward's gathers), frees
# them and does it again, 10 times -> its minor page faults. glibc's defaults trim the freed 96 MB
# off the heap each time (its trim threshold follows the mmap threshold, at most 64 MB), so each
# round faults them in again.
_FAULTS = """
import resource, sys
import numpy as np
if sys.argv[1] == "tuned":
    from helios_lpr.allocator import keep_freed_memory
    print(keep_freed_memory(), file=sys.stderr)
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(10):
    buffers = [np.ones(3 << 20, dtype=np.float32) for _ in range(8)]  # 8 x 12 MB
    del buffers
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def _faults(mode: str, env: dict[str, str] | None = None) -> int:
    out = subprocess.run([sys.executable, "-c", _FAULTS, mode], capture_output=True, text=True,
                         check=True, env={**os.environ, **(env or {})})
    return int(out.stdout.strip())


@glibc_only
def test_tuned_allocator_reuses_freed_buffers_instead_of_faulting_them_in_again():
    system, tuned = _faults("system"), _faults("tuned")
    assert tuned < system / 4  # measured 4,124 against 41,100-45,699 (2-core AMD EPYC)


@glibc_only
def test_helios_malloc_system_keeps_glibc_defaults():
    opted_out, tuned = _faults("tuned", {"HELIOS_MALLOC": "system"}), _faults("tuned")
    assert opted_out > 4 * tuned


@glibc_only
def test_keep_freed_memory_is_idempotent(monkeypatch):
    monkeypatch.delenv("HELIOS_MALLOC", raising=False)
    assert allocator.keep_freed_memory() is True
    assert allocator.keep_freed_memory() is True


def test_keep_freed_memory_is_a_no_op_off_linux(monkeypatch):
    monkeypatch.setattr(allocator, "_applied", False)
    monkeypatch.setattr(allocator.sys, "platform", "darwin")
    assert allocator.keep_freed_memory() is False


@glibc_only
def test_the_helios_command_tunes_the_allocator_before_its_work(monkeypatch):
    from typer.testing import CliRunner

    from helios_lpr.cli import app

    monkeypatch.delenv("HELIOS_MALLOC", raising=False)
    monkeypatch.setattr(allocator, "_applied", False)
    result = CliRunner().invoke(app, ["dump-config"])
    assert result.exit_code == 0, result.output
    assert allocator._applied is True
