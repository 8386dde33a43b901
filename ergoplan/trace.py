"""The trace of a run and the files made from it.

Every number of ``summary.json`` is derived here from the trace (V, positions, visits), so it can be
re-derived by anyone holding ``trace.npz`` and the visit list. Files are written to a temporary name
in the target folder and renamed, so a failed or interrupted run leaves no half-written output.
"""
from __future__ import annotations

import io
import json
import os
import tempfile
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .schedule.visits import Visit


@dataclass
class Trace:
    """What a run produced. Arrays are indexed by step k = 0..K."""

    problem: str
    schedule: str
    motion: str
    law: str | None
    V: np.ndarray            # (K+1,) V_k
    positions: np.ndarray    # (K+1, N, 2) grid units; positions[k] deposits into ρ_k
    target: np.ndarray       # (K+1,) 1-based target hole, 0 when the method has none
    phase: np.ndarray        # (K+1,) 0 in transit, 1 when every agent is in the target hole
    visits: list[Visit]
    first_hole: int | None
    grid: dict               # lower, upper, resolution, shape
    wall_seconds: float = 0.0
    extra: dict = field(default_factory=dict)  # method-specific figures (mpc_*, plan_*)

    @property
    def steps(self) -> int:
        return len(self.V) - 1

    @property
    def agents(self) -> int:
        return self.positions.shape[1]

    def summary(self) -> dict:
        return summarize(self)


def max_step(positions: np.ndarray) -> float:
    """Largest single-step move of any agent (grid units)."""
    if len(positions) < 2:
        return 0.0
    return float(np.linalg.norm(np.diff(positions, axis=0), axis=2).max())


def summarize(trace: Trace) -> dict:
    """summary.json of DESIGN.md, every figure computed from the trace."""
    V = trace.V
    out = {
        "problem": trace.problem,
        "schedule": trace.schedule,
        "motion": trace.motion,
        "law": trace.law,
        "steps": trace.steps,
        "agents": trace.agents,
        "V_final": float(V[-1]),
        "V_integral": float(V.sum()),
        "V_min": float(V.min()),
        "first_hole": trace.first_hole,
        "visits": [v.to_json() for v in trace.visits],
        "max_step": max_step(trace.positions),
        "wall_seconds": float(trace.wall_seconds),
        "grid": trace.grid,
        "theorem1_held": sum(v.theorem1_ok for v in trace.visits if v.complete),
        "theorem1_checked": sum(v.complete for v in trace.visits),
        "capped_visits": sum(v.capped for v in trace.visits),
    }
    out.update(trace.extra)
    return out


# -- atomic files ---------------------------------------------------------------------------------
def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


#: Modes an ordinary open()/mkdir() would give (0666/0777 less the umask); mkstemp/mkdtemp use 0600/0700.
FILE_MODE = 0o666 & ~_umask()
DIR_MODE = 0o777 & ~_umask()


@contextmanager
def atomic_path(path: str | Path, suffix: str = ".part"):
    """Yield a temporary path beside ``path`` (ending in ``suffix``, for writers that pick a format
    from it); rename it onto ``path`` only if the block succeeds, else remove it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    os.fchmod(fd, FILE_MODE)
    os.close(fd)
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def write_bytes_atomic(path: str | Path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def json_bytes(obj) -> bytes:
    """The JSON every output file is written as: indented, strict (NaN/inf refused), a final newline."""
    return (json.dumps(obj, indent=2, allow_nan=False) + "\n").encode()


def write_json_atomic(path: str | Path, obj) -> None:
    write_bytes_atomic(path, json_bytes(obj))


def trace_arrays(trace: Trace) -> dict[str, np.ndarray]:
    """The four arrays of trace.npz (DESIGN.md)."""
    return {
        "V": np.asarray(trace.V, dtype=np.float64),
        "positions": np.asarray(trace.positions, dtype=np.float64),
        "target": np.asarray(trace.target, dtype=np.int64),
        "phase": np.asarray(trace.phase, dtype=np.int8),
    }


def waypoints_csv(trace: Trace) -> bytes:
    """The mission hand-off: one row per step and agent, ``k,agent,x,y,target,phase``."""
    K1, N, _ = trace.positions.shape
    k = np.repeat(np.arange(K1), N)
    agent = np.tile(np.arange(1, N + 1), K1)
    xy = trace.positions.reshape(-1, 2)
    buf = io.StringIO()
    buf.write("k,agent,x,y,target,phase\n")
    rows = np.column_stack([k, agent])
    tgt = np.repeat(trace.target, N)
    ph = np.repeat(trace.phase, N)
    for (kk, aa), (x, y), t, p in zip(rows, xy, tgt, ph):
        buf.write(f"{kk},{aa},{x:.6f},{y:.6f},{t},{p}\n")
    return buf.getvalue().encode()


@contextmanager
def signals_deferred():
    """Hold SIGINT/SIGTERM back while a group of renames completes (main thread only)."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    held = {signal.SIGINT, signal.SIGTERM}
    old = signal.pthread_sigmask(signal.SIG_BLOCK, held)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def write_files_atomic(out_dir: str | Path, payload: dict[str, bytes]) -> None:
    """Write several files into ``out_dir`` as one step: every file goes to a temporary name first,
    then all are renamed with signals held back, so an interruption leaves none or all of them."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    staged = []
    try:
        for name, data in payload.items():
            fd, tmp = tempfile.mkstemp(prefix=f".{name}.", suffix=".part", dir=out_dir)
            staged.append((tmp, out_dir / name))
            os.fchmod(fd, FILE_MODE)
            with os.fdopen(fd, "wb") as fh:
                fh.write(data)
        with signals_deferred():
            for tmp, final in staged:
                os.replace(tmp, final)
            staged = []
    finally:
        for tmp, _ in staged:
            try:
                os.unlink(tmp)
            except FileNotFoundError:
                pass


def write_run(trace: Trace, out_dir: str | Path, *, waypoints: bool = True) -> dict:
    """Write summary.json, trace.npz (and waypoints.csv) into ``out_dir``; return the summary."""
    summary = summarize(trace)
    buf = io.BytesIO()
    np.savez_compressed(buf, **trace_arrays(trace))
    payload = {"trace.npz": buf.getvalue()}
    if waypoints:
        payload["waypoints.csv"] = waypoints_csv(trace)
    payload["summary.json"] = json_bytes(summary)
    write_files_atomic(out_dir, payload)
    return summary


def check_writable(path: str | Path, *, folder: bool, flag: str = "--out") -> None:
    """Refuse (FlagError) an output ``path`` (a folder, or a file) that cannot be written, before any
    work is done and without creating anything."""
    from .errors import FlagError

    path = Path(path)
    if path.exists() and path.is_dir() != folder:
        raise FlagError(flag, f"{path} exists and is {'not ' if folder else ''}a folder, "
                              f"expected {'a folder' if folder else 'a file path'}")
    probe = path if path.exists() else path.parent
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if not probe.is_dir():
        raise FlagError(flag, f"{path}: {probe} is not a folder")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise FlagError(flag, f"{path}: {probe} is not writable")
