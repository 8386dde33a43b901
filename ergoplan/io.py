"""Everything a command does to the file system and the terminal besides computing: atomic writes
(temporary name, then rename), the one JSON encoding, signals held back or deferred, ``--out``
checks, and the progress bar on stderr."""
from __future__ import annotations

import json
import os
import signal
import sys
import tempfile
import threading
from contextlib import contextmanager
from pathlib import Path

from .errors import FlagError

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


@contextmanager
def signals_deferred():
    """Hold SIGINT/SIGTERM back while a group of renames completes (main thread only)."""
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


def check_writable(path: str | Path, *, folder: bool, flag: str = "--out") -> None:
    """Refuse (FlagError) an output ``path`` (a folder, or a file) that cannot be written, before any
    work is done and without creating anything."""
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


class _Interrupt:
    requested = False


@contextmanager
def interrupts_deferred():
    """While the loop runs, SIGINT only sets a flag that the loop reads between steps: a
    KeyboardInterrupt raised inside a compiled kernel would surface as a SystemError."""
    flag = _Interrupt()
    if threading.current_thread() is not threading.main_thread():
        yield flag
        return

    def handler(signum, frame):
        flag.requested = True

    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:  # the caller ignores Ctrl-C: keep it so
        yield flag
        return
    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield flag
    finally:
        signal.signal(signal.SIGINT, previous)


def progress_bar(total: int, progress: bool | None, unit: str = "step", **options):
    """A tqdm bar on stderr, or None: ``progress`` None means 'when stderr is a terminal'."""
    if progress is None:
        progress = sys.stderr.isatty()
    if not progress:
        return None
    from tqdm import tqdm
    tqdm.monitor_interval = 0   # no monitor thread: a run's look-ahead may fork workers (see fork_workers)
    return tqdm(total=total, unit=unit, file=sys.stderr, leave=False, **options)
