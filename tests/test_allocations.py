"""The allocator setting of the command line (resources.map_large_allocations): a grid-sized array freed
goes back to the system, where glibc's default keeps it (measured on this process's resident memory)."""
from __future__ import annotations

import subprocess
import sys

import pytest

PROBE = """
import sys, numpy as np
from ergoplan.resources import map_large_allocations
def rss():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096
took = map_large_allocations() if sys.argv[1] == "on" else False
a = np.ones(4_000_000); del a                  # a freed 4-10^6-cell array raises glibc's threshold
b = [np.ones(4_000_000) for _ in range(3)]
before = rss(); del b[1]; after = rss()       # one freed between two live ones
print(took, (before - after) / 2**20)
"""


def _returned(setting: str) -> tuple[str, float]:
    out = subprocess.run([sys.executable, "-c", PROBE, setting], capture_output=True, text=True, check=True)
    took, mib = out.stdout.split()
    return took, float(mib)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc and /proc only")
def test_a_freed_grid_sized_array_returns_to_the_system():
    took, returned = _returned("on")
    if took != "True":
        pytest.skip("not glibc: mallopt is unavailable")
    assert returned > 25.0                      # the 30.5 MiB array
    assert _returned("off")[1] < 5.0            # the default keeps it: the setting is what returns it
