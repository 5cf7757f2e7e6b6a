"""The allocator setting of sah_cli.runtime: in effect in the CLI's process, off with SAH_MALLOC_TUNING=0.

Counted, not timed: a 4 MiB buffer allocated, touched and freed 20 times cost 512 page faults with
glibc's default thresholds on the development machine and 0 with sah's, which keep it in the heap.
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

_PROBE = """
import resource, sys
import numpy as np
from sah_cli.runtime import tune_allocator
ok = tune_allocator()
assert tune_allocator() == ok  # idempotent
np.ones(1 << 20, dtype=np.float32)  # first round: the heap grows (faults expected)
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(20):
    a = np.ones(1 << 20, dtype=np.float32)  # 4 MiB, touched
    del a
print(int(ok), resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def _probe(flag: str) -> tuple[bool, int]:
    env = {**os.environ, "SAH_MALLOC_TUNING": flag}
    out = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, check=True)
    ok, faults = out.stdout.split()
    return ok == "1", int(faults)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc mallopt is Linux-only")
def test_tuned_allocator_reuses_large_buffers():
    ok, faults = _probe("1")
    if not ok:
        pytest.skip("not glibc: tune_allocator leaves the allocator alone")
    assert faults < 200, f"{faults} page faults in 20 rounds of a 4 MiB buffer: the heap did not keep it"


def test_tuning_can_be_switched_off():
    ok, _ = _probe("0")
    assert ok is False


def test_cli_sets_it(monkeypatch):
    """`sah` (any command) calls tune_allocator before the work starts."""
    from sah_cli.cli import main as cli

    calls = []
    monkeypatch.setattr(cli, "tune_allocator", lambda: calls.append(1) or True)
    assert cli.main([]) == 0
    assert calls == [1]
