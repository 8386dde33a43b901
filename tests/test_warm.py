"""``python -m ergoplan.warm`` (``make install``) leaves nothing for a report to compile: after it, a short
report under the same fresh numba cache adds no specialisation to any kernel's cache index. Each index is read
as numba writes it (a version pickle, then the source stamp and the overloads keyed by signature), so a
kernel compiled for a new type (a read-only array where the warm-up passed a writable one) shows as a new key.

Slow: it compiles every kernel from nothing (~40 s) in a cache folder of its own."""
from __future__ import annotations

import os
import pickle
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def cache_keys(folder: Path) -> set[tuple[str, str]]:
    """(index file, signature) of every overload in the numba cache under ``folder``."""
    keys = set()
    for index in folder.rglob("*.nbi"):
        with open(index, "rb") as f:
            pickle.load(f)                            # numba's version
            _stamp, overloads = pickle.loads(f.read())
        keys |= {(index.name, str(key[0])) for key in overloads}
    return keys


@pytest.mark.slow
def test_a_report_after_the_warm_up_compiles_nothing(tmp_path):
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "cache"))
    run = dict(env=env, cwd=tmp_path, check=True, capture_output=True, timeout=900)
    subprocess.run([sys.executable, "-m", "ergoplan.warm", "--problems", str(ROOT / "problems")], **run)
    warmed = cache_keys(tmp_path / "cache")
    assert any(name.startswith("kernels.deposit_step") for name, _ in warmed)   # the cache is where we look
    subprocess.run([sys.executable, "-m", "ergoplan", "report", str(ROOT / "problems" / "paper_4holes.toml"),
                    "--steps", "30", "--workers", "2", "--out", str(tmp_path / "r.pdf")], **run)
    assert cache_keys(tmp_path / "cache") - warmed == set()
