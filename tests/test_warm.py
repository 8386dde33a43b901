"""``python -m ergoplan.warm`` (``make install``) leaves nothing for a report to compile: after it, a short
report under the same fresh numba cache adds no specialisation to any kernel's cache index. Each index is read
as numba writes it (a version pickle, then the source stamp and the overloads keyed by signature), so a
kernel compiled for a new type (a read-only array where the warm-up passed a writable one) shows as a new key
(slow: it compiles every kernel from nothing, ~40 s, in a cache folder of its own). And ``--if-needed`` (the
suite's first step) skips only a warm-up recorded for the same kernel sources, versions and missions."""
from __future__ import annotations

import json
import os
import pickle
import subprocess
import sys
from pathlib import Path

import pytest

from ergoplan import KERNEL_SOURCES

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


def test_if_needed_skips_only_a_warm_up_of_the_same_sources(tmp_path, monkeypatch, capsys):
    from ergoplan import warm

    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))
    calls = []
    monkeypatch.setattr(warm, "warm", lambda problems: calls.append(problems) or 0.0)
    assert warm.main(["--if-needed"]) == 0 and len(calls) == 1          # no record: it warms, then records
    record = json.loads((tmp_path / "warm.json").read_text(encoding="utf-8"))
    assert record == warm.stamp() and set(record["sources"]) == set(KERNEL_SOURCES)
    assert warm.main(["--if-needed"]) == 0 and len(calls) == 1          # the same sources: nothing to do
    assert "nothing to do" in capsys.readouterr().out
    for stale in ({**record, "numba": "0.0"}, {**record, "sources": {**record["sources"], KERNEL_SOURCES[0]: [0, 0]}}):
        (tmp_path / "warm.json").write_text(json.dumps(stale), encoding="utf-8")
        assert warm.main(["--if-needed"]) == 0                           # a touched module, another numba
    assert len(calls) == 3
    assert warm.main([]) == 0 and len(calls) == 4                        # without the flag: always
    (tmp_path / "warm.json").write_text("{", encoding="utf-8")           # a torn record is no record
    assert not warm.is_warm()
