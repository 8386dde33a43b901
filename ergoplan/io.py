"""Everything a command does to the file system and the terminal besides computing: the ``--out``
checks, atomic writes (temporary name, then rename) recorded in the invocation's output log so that a
failed or interrupted command can take them back, the one JSON encoding, the signal policy (SIGINT,
SIGTERM and SIGHUP alike), and the progress bar on stderr.

Replacement rule: a final rename goes only over nothing, a regular file, or a folder that carries
ergoplan's marker file ``.ergoplan`` (or, for folders written before the marker existed, holds
nothing but run folders with a summary.json or error.json). Never over a device, FIFO, socket or a
symbolic link."""
from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import stat
import sys
import tempfile
import threading
from contextlib import contextmanager
from pathlib import Path

from .errors import FlagError, OutputError

def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


#: Modes an ordinary open()/mkdir() would give (0666/0777 less the umask); mkstemp/mkdtemp use 0600/0700.
FILE_MODE = 0o666 & ~_umask()
DIR_MODE = 0o777 & ~_umask()
#: The file in every folder ergoplan stages and renames whole (a report's runs, a sweep's runs):
#: such a folder may later be replaced by a new one.
MARKER = ".ergoplan"
#: Longest path shown in a message (characters).
SHOWN = 120


def _shown(path) -> str:
    text = str(path)
    return text if len(text) <= SHOWN else text[:SHOWN - 1] + "…"


def file_kind(mode: int) -> str:
    """What a stat mode is, in words ("a FIFO", "a folder", …), for messages."""
    for test, name in ((stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                       (stat.S_ISFIFO, "a FIFO"), (stat.S_ISSOCK, "a socket"), (stat.S_ISLNK, "a symbolic link"),
                       (stat.S_ISDIR, "a folder"), (stat.S_ISREG, "a regular file")):
        if test(mode):
            return name
    return "not a regular file"


def _lstat(path: Path):
    try:
        return os.lstat(path)
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise FlagError("--out", f"{_shown(path)}: cannot be examined ({exc.strerror})") from None


def _check_takes_files(folder: Path, path: Path, flag: str) -> None:
    """FlagError naming ``flag`` and the output ``path`` unless a file can be created in ``folder`` (the
    one that will hold the output): its permission bits, then a temporary file made and removed at once.
    ``os.access`` asks only the permission bits, and some refusals come from elsewhere: a pseudo file
    system (/proc, /sys), a mount that squashes root, an access-control list."""
    where = "the folder" if folder == path else _shown(folder)
    if not os.access(folder, os.W_OK | os.X_OK):
        raise FlagError(flag, f"{_shown(path)}: {where} is not writable")
    try:
        with signals_deferred():
            fd, tmp = tempfile.mkstemp(prefix=".ergoplan-probe.", dir=folder)
            os.close(fd)
            os.unlink(tmp)
    except OSError as exc:
        raise FlagError(flag, f"{_shown(path)}: no file can be created in {where} "
                              f"({exc.strerror or type(exc).__name__})") from None


# ---------------------------------------------------------------------------------------------
# --out checks (before any work) and the replacement rule (at every final rename)
# ---------------------------------------------------------------------------------------------
def check_writable(path: str | Path, *, folder: bool, flag: str = "--out", names=()) -> None:
    """Refuse (FlagError naming ``flag``) an output ``path`` that cannot be written, before any work is
    done and leaving nothing behind (a probe file is created in the folder that will hold the output
    and removed at once).

    ``folder`` False: ``path`` is a file output: nothing there, or a regular file (an earlier output,
    which the command will replace); never a folder, device, FIFO, socket or symbolic link.
    ``folder`` True: nothing there, or a folder (a symbolic link to a folder is followed) that is
    writable; ``names`` are the entries the command will replace inside it, each nothing or a regular file.
    In both cases the nearest existing ancestor must be a writable folder (missing ones are created later).
    """
    if not str(path).strip():   # before Path(): Path("") is "."
        raise FlagError(flag, "found an empty path, expected a file or folder path")
    path = Path(path)
    st = _lstat(path)
    want = "a folder path" if folder else "a file path"
    if st is not None:
        if folder and stat.S_ISLNK(st.st_mode):
            try:
                st = os.stat(path)
            except OSError:
                raise FlagError(flag, f"{_shown(path)} is a broken symbolic link, expected {want}") from None
        if folder and not stat.S_ISDIR(st.st_mode):
            raise FlagError(flag, f"{_shown(path)} exists and is {file_kind(st.st_mode)}, expected a folder or nothing")
        if not folder and not stat.S_ISREG(st.st_mode):
            raise FlagError(flag, f"{_shown(path)} exists and is {file_kind(st.st_mode)}, "
                                  f"expected a regular file (an earlier output) or nothing")
        if not folder:
            _check_not_input(path, st)
        if folder:
            _check_takes_files(path, path, flag)
            for name in names:
                inner = _lstat(path / name)
                if inner is not None and not stat.S_ISREG(inner.st_mode):
                    raise FlagError(flag, f"{_shown(path / name)} exists and is {file_kind(inner.st_mode)}, "
                                          f"expected a regular file or nothing")
                if inner is not None:
                    _check_not_input(path / name, inner)
            return
    probe = path.parent if st is None or not folder else path
    while _lstat(probe) is None and probe != probe.parent:
        probe = probe.parent
    if not probe.is_dir():
        raise FlagError(flag, f"{_shown(path)}: {_shown(probe)} is not a folder")
    _check_takes_files(probe, path, flag)
    _check_name_lengths(path, probe, folder=folder, flag=flag)


#: Bytes an output's temporary name adds to its own (".NAME." + 8 random characters + ".part.gif"; a
#: report's runs folder, "<stem>_runs", staged as ".<stem>_runs.XXXXXXXX.part").
TEMP_NAME_EXTRA = 24


def _check_name_lengths(path: Path, probe: Path, *, folder: bool, flag: str) -> None:
    """The folders to be created below ``probe`` (the nearest existing one) and, for a file output, the
    temporary name it is written under must fit the file system's limits on a name and a path: else the
    command would fail at its first write, after the work."""
    try:
        name_max, path_max = os.pathconf(probe, "PC_NAME_MAX"), os.pathconf(probe, "PC_PATH_MAX")
    except (OSError, ValueError):   # the system does not say
        return
    for part in path.relative_to(probe).parts:
        if len(os.fsencode(part)) > name_max:
            raise FlagError(flag, f"{_shown(path)}: the name {_shown(part)} is {len(os.fsencode(part))} bytes, "
                                  f"expected at most {name_max}")
    if not folder and len(os.fsencode(path.name)) + TEMP_NAME_EXTRA > name_max:
        raise FlagError(flag, f"{_shown(path)}: the file name is {len(os.fsencode(path.name))} bytes, expected at "
                              f"most {name_max - TEMP_NAME_EXTRA} (it is written under a temporary name "
                              f"{TEMP_NAME_EXTRA} bytes longer, at most {name_max})")
    if len(os.fsencode(str(path))) + TEMP_NAME_EXTRA > path_max:
        raise FlagError(flag, f"{_shown(path)}: the path is {len(os.fsencode(str(path)))} bytes, expected at most "
                              f"{path_max - TEMP_NAME_EXTRA}")


def check_file_out(path: str | Path, suffix: str, flag: str = "--out") -> None:
    """A file output with its own kind (``suffix``, e.g. ".pdf", ".gif": case aside, the path must end in
    it), then ``check_writable`` as a file. Light on purpose: the commands call it before their heavy imports."""
    if Path(path).suffix.lower() != suffix:   # the path as given: Path('') would show as '.'
        raise FlagError(flag, f"found {str(path)!r}, expected a path ending in {suffix}")
    check_writable(path, folder=False, flag=flag)


def report_runs_dir(out_pdf: str | Path) -> Path:
    """A report's runs folder: ``<stem>_runs`` beside the PDF."""
    out_pdf = Path(out_pdf)
    return out_pdf.with_name(out_pdf.stem + "_runs")


def check_report_out(out_pdf: str | Path, runs_dir: str | Path | None = None) -> None:
    """``--out`` of a report, before any work: the PDF path is nothing or a regular file (an earlier
    report), and the runs folder beside it (``report_runs_dir``) nothing or a folder an earlier report wrote."""
    check_file_out(out_pdf, ".pdf")
    runs_dir = Path(runs_dir) if runs_dir is not None else report_runs_dir(out_pdf)
    if runs_dir.exists() or runs_dir.is_symlink():
        check_folder_replaceable(runs_dir)


def check_folder_replaceable(path: str | Path, flag: str = "--out") -> None:
    """Refuse a ``path`` that a staged folder may not replace: anything but nothing or a folder
    ergoplan wrote (its marker file, or only run folders inside)."""
    path = Path(path)
    st = _lstat(path)
    if st is None:
        check_writable(path, folder=True, flag=flag)
        return
    if not stat.S_ISDIR(st.st_mode):
        raise FlagError(flag, f"{_shown(path)} exists and is {file_kind(st.st_mode)}, "
                              f"expected a folder ergoplan wrote, or nothing")
    if not _written_by_ergoplan(path):
        raise FlagError(flag, f"{_shown(path)} exists and was not written by ergoplan (no {MARKER} file), "
                              f"expected a folder ergoplan wrote, or nothing; move it away")
    _check_takes_files(path.parent, path, flag)


def _written_by_ergoplan(path: Path) -> bool:
    if (path / MARKER).is_file():
        return True
    try:
        entries = list(os.scandir(path))
    except OSError:
        return False
    return all(e.is_dir(follow_symlinks=False) and any((Path(e.path) / n).is_file()
                                                     for n in ("summary.json", "error.json"))
               for e in entries)


def _check_replace(final: Path) -> None:
    st = _lstat(final)
    if st is not None and not stat.S_ISREG(st.st_mode):
        raise FlagError("--out", f"{_shown(final)} is {file_kind(st.st_mode)}, not replaced (expected a regular "
                                 f"file or nothing)")
    _check_not_input(final, st)


# ---------------------------------------------------------------------------------------------
# the invocation's input files: an output never replaces one
# ---------------------------------------------------------------------------------------------
_INPUTS: dict[tuple[int, int], str] = {}   # (st_dev, st_ino) of each file this process read as input → its name


def note_input(st: os.stat_result, shown: str) -> None:
    """Record a file the command read as its input (a problem, sweep or raster map file; ``st`` its
    stat): no output of this process may replace it."""
    _INPUTS[(st.st_dev, st.st_ino)] = shown


def _check_not_input(path: Path, st=None) -> None:
    """FlagError naming --out if ``path`` is one of this command's input files (``note_input``)."""
    st = _lstat(path) if st is None else st
    name = None if st is None else _INPUTS.get((st.st_dev, st.st_ino))
    if name is not None:
        raise FlagError("--out", f"{_shown(path)} is this command's input {name}, expected another path "
                                 f"(an output never replaces an input)")


# ---------------------------------------------------------------------------------------------
# the output log: what this invocation wrote, to take back if it fails or is interrupted
# ---------------------------------------------------------------------------------------------
class OutputLog:
    """The files and folders one command created or replaced, in order. ``rollback`` removes what was
    created and puts back what was replaced (kept as a hard link until ``commit``)."""

    def __init__(self):
        self.pid = os.getpid()
        self.entries: list[tuple[str, Path, Path | None]] = []   # (kind, final, backup)

    def created_dirs(self, path: Path) -> None:
        """Create ``path`` and its missing ancestors, noting the ones made here."""
        missing = []
        p = path
        while _lstat(p) is None and p != p.parent:
            missing.append(p)
            p = p.parent
        for d in reversed(missing):   # one at a time, each noted once made: a failure takes back the rest
            d.mkdir(exist_ok=True)
            self.entries.append(("dir", d, None))

    def before_replace(self, final: Path) -> None:
        st = _lstat(final)
        if st is None:
            self.entries.append(("file", final, None))
            return
        backup = final.with_name(f".{final.name}.{os.getpid()}.old")
        try:
            if stat.S_ISDIR(st.st_mode):
                os.replace(final, backup)
                self.entries.append(("olddir", final, backup))
            else:
                os.link(final, backup)
                self.entries.append(("oldfile", final, backup))
        except OSError:   # no hard links here: the old file cannot be restored
            self.entries.append(("file", final, None))

    def rollback(self) -> None:
        with signals_deferred():
            for kind, final, backup in reversed(self.entries):
                try:
                    if kind == "file":
                        _remove(final)
                    elif kind == "oldfile":
                        os.replace(backup, final)
                    elif kind == "olddir":
                        _remove(final)
                        os.replace(backup, final)
                    elif kind == "dir":
                        os.rmdir(final)
                except OSError:
                    pass
            self.entries = []

    def commit(self) -> None:
        for kind, _, backup in self.entries:
            if backup is not None:
                _remove(backup)
        self.entries = []


_LOGS: list[OutputLog] = []   # the command's log (main() opens one per invocation)


def _log() -> OutputLog | None:
    log = _LOGS[-1] if _LOGS else None
    return log if log is not None and log.pid == os.getpid() else None   # not in a forked worker


def _remove(path: Path) -> None:
    try:
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        else:
            os.unlink(path)
    except FileNotFoundError:
        pass


@contextmanager
def output_transaction():
    """Every file and folder written through this module inside the block is noted; if the block
    raises (an error, an interrupt), they are removed and what they replaced is put back."""
    log = OutputLog()
    _LOGS.append(log)
    try:
        yield log
    except BaseException:
        log.rollback()
        raise
    else:
        log.commit()
    finally:
        _LOGS.remove(log)


#: What a file system answers when it refuses a write it had let the ``--out`` checks through.
STORAGE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS, errno.EIO})


@contextmanager
def _writing(path: Path, *, only_storage: bool = False):
    """An OSError in the block becomes OutputError naming ``path``. ``only_storage``: the block also
    computes (a writer that draws as it writes), so only the file system's refusals (STORAGE_ERRNOS) are
    taken as the output's; any other OSError stays what it is."""
    try:
        yield
    except OutputError:
        raise
    except OSError as exc:
        if only_storage and exc.errno not in STORAGE_ERRNOS:
            raise
        raise OutputError(_shown(path), exc.strerror or type(exc).__name__) from exc


class _GuardedStdout:
    """The command's standard output (``guarded_stdout``): a write or flush the system refuses (stdout
    sent to a full disk, say) is an OutputError naming standard output."""

    def __init__(self, stream):
        self._stream = stream

    def _guarded(self, call, *args):
        try:
            return call(*args)
        except BrokenPipeError:   # the reader went away (``| head``): the command's own exit path
            raise
        except OSError as exc:
            raise OutputError("standard output", exc.strerror or type(exc).__name__, flag=None) from exc

    def write(self, text):
        return self._guarded(self._stream.write, text)

    def flush(self):
        return self._guarded(self._stream.flush)

    def __getattr__(self, name):
        return getattr(self._stream, name)


@contextmanager
def guarded_stdout():
    """For one command: ``sys.stdout`` wrapped (``_GuardedStdout``) and flushed at the end of the block,
    inside it, so that a refused write is the command's failure (its outputs taken back, one line)."""
    stream = sys.stdout
    if stream is None:   # started with its stdout closed: print() writes nothing
        yield
        return
    sys.stdout = _GuardedStdout(stream)
    try:
        yield
        sys.stdout.flush()
    finally:
        sys.stdout = stream


def make_dirs(path: str | Path) -> Path:
    """``mkdir -p`` that the output log can take back."""
    path = Path(path)
    log = _log()
    with _writing(path):
        if log is None:
            path.mkdir(parents=True, exist_ok=True)
        else:
            log.created_dirs(path)
    return path


def _replace(tmp, final: Path) -> None:
    _check_replace(final)
    log = _log()
    if log is not None:
        log.before_replace(final)
    os.replace(tmp, final)


def replace_folder(staged: str | Path, final: str | Path) -> None:
    """Put the staged folder ``staged`` (which gets the marker file) at ``final``: over nothing or an
    older folder ergoplan wrote (check_folder_replaceable), with signals held back."""
    staged, final = Path(staged), Path(final)
    check_folder_replaceable(final)
    (staged / MARKER).write_bytes(b"written by ergoplan; this folder may be replaced by the next run\n")
    os.chmod(staged, DIR_MODE)   # mkdtemp makes it owner-only
    with signals_deferred():
        log = _log()
        old = None
        if log is not None:
            log.before_replace(final)
        elif _lstat(final) is not None:
            old = final.with_name(f".{final.name}.{os.getpid()}.old")
            os.replace(final, old)
        os.replace(staged, final)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)


@contextmanager
def staged_folder(final: str | Path):
    """Yield an empty temporary folder beside ``final``; at the end of the block it replaces
    ``final`` (replace_folder); on any exception it is removed."""
    final = Path(final)
    make_dirs(final.parent)
    with _writing(final):
        tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.", suffix=".part", dir=final.parent))
    try:
        try:
            with _writing(final, only_storage=True):
                yield tmp
        except OutputError as exc:   # a file inside the stage: named where it was going
            if not exc.path.startswith(f"{tmp}{os.sep}"):
                raise
            raise OutputError(_shown(final / exc.path[len(f"{tmp}{os.sep}"):]), exc.reason) from exc.__cause__
        with _writing(final):
            replace_folder(tmp, final)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


@contextmanager
def atomic_path(path: str | Path, suffix: str = ".part"):
    """Yield a temporary path beside ``path`` (ending in ``suffix``, for writers that pick a format
    from it); rename it onto ``path`` only if the block succeeds (and ``path`` is nothing or a
    regular file), else remove it."""
    path = Path(path)
    make_dirs(path.parent)
    with _writing(path):
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
        os.fchmod(fd, FILE_MODE)
        os.close(fd)
    try:
        with _writing(path, only_storage=True):
            yield Path(tmp)
        with signals_deferred(), _writing(path):
            _replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def write_bytes_atomic(path: str | Path, data: bytes) -> None:
    with atomic_path(path) as tmp, _writing(Path(path)):
        tmp.write_bytes(data)


def json_bytes(obj) -> bytes:
    """The JSON every output file is written as: indented, strict (NaN/inf refused), a final newline."""
    return (json.dumps(obj, indent=2, allow_nan=False) + "\n").encode()


def write_json_atomic(path: str | Path, obj) -> None:
    write_bytes_atomic(path, json_bytes(obj))


def write_files_atomic(out_dir: str | Path, payload: dict[str, bytes]) -> None:
    """Write several files into ``out_dir`` as one step: every file goes to a temporary name first,
    then all are renamed with signals held back, so an interruption leaves none or all of them."""
    out_dir = make_dirs(out_dir)
    staged = []
    try:
        for name, data in payload.items():
            _check_replace(out_dir / name)
            with _writing(out_dir / name):
                fd, tmp = tempfile.mkstemp(prefix=f".{name}.", suffix=".part", dir=out_dir)
                staged.append((tmp, out_dir / name))
                os.fchmod(fd, FILE_MODE)
                with os.fdopen(fd, "wb") as fh:
                    fh.write(data)
        with signals_deferred():
            for tmp, final in staged:
                with _writing(final):
                    _replace(tmp, final)
            staged = []
    finally:
        for tmp, _ in staged:
            try:
                os.unlink(tmp)
            except FileNotFoundError:
                pass


# ---------------------------------------------------------------------------------------------
# signals: SIGINT, SIGTERM and SIGHUP are one interrupt (exit 130), taken once
# ---------------------------------------------------------------------------------------------
#: The signals a command takes as its interrupt (exit 130): Ctrl-C, a kill, and the hangup of a closed
#: terminal or dropped ssh session (a command started under ``nohup`` ignores it, and keeps ignoring it).
HELD = (signal.SIGINT, signal.SIGTERM) + ((signal.SIGHUP,) if hasattr(signal, "SIGHUP") else ())
#: In a worker: the parent's to take for the process group (it ends its workers itself).
LEFT_TO_PARENT = tuple(s for s in HELD if s != signal.SIGTERM)


class _Signals:
    installed = False   # interrupt_policy is active in this process
    fired = False       # an interrupt was taken: later ones are ignored while the command cleans up


def _on_signal(signum, frame):
    if _Signals.fired:
        return
    _Signals.fired = True
    raise KeyboardInterrupt


def interrupted() -> bool:
    """Whether SIGINT, SIGTERM or SIGHUP arrived during the current interrupt_policy."""
    return _Signals.fired


@contextmanager
def interrupt_policy(final: bool = False):
    """The commands' policy: SIGINT, SIGTERM and SIGHUP (HELD) raise KeyboardInterrupt (main thread; exit 130),
    once — a second signal while the command cleans up (ends its workers, removes what it wrote) is
    ignored. A signal the caller ignores stays ignored.

    ``final``: the policy of the process's own command line, after which nothing runs but the exit. The
    signals are then left ignored when it ends, not given back their earlier handlers. By then the
    command's outputs are committed or taken back, and what happened inside decides its exit code, so
    a later signal can change nothing true. Given back, a Ctrl-C in the interpreter's teardown (a
    quarter of a second after numba, CasADi and the rest) killed the process by SIGINT. A shell reads
    that as 130, "interrupted", though the outputs were kept; once in 30 probes it crashed instead.
    They are also held in the main thread's mask from then on: once in some 60 group Ctrl-Cs to a sweep,
    an interrupted sweep printed its line and was then killed by SIGINT all the same (−2, not 130), so
    something in the teardown had given SIGINT its default disposition again (not found which)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.getsignal(s) for s in HELD}
    _Signals.fired = False
    try:
        for s in HELD:
            if previous[s] is not signal.SIG_IGN:
                signal.signal(s, _on_signal)
        _Signals.installed = True
        yield
    finally:
        _Signals.installed = False
        for s, handler in previous.items():
            signal.signal(s, signal.SIG_IGN if final else handler if handler is not None else signal.SIG_DFL)
        if final:   # and held: no library's teardown that gives them a default disposition again can end us
            signal.pthread_sigmask(signal.SIG_BLOCK, set(HELD))


# the main thread as this process knew it: in a child forked from another thread, threading.main_thread()
# is that thread (the threading module rebinds it after a fork), this object is not
_MAIN_THREAD = threading.main_thread()


def forked_off_main_thread() -> bool:
    """Whether this process runs in a thread other than its first process's main thread: a child that
    another thread forked (a pool's worker-handler thread replacing a dead worker)."""
    return threading.current_thread() is not _MAIN_THREAD


def child_signals(parent: int | None = None) -> None:
    """In a worker process this process forked: SIGINT and SIGHUP ignored (the parent takes a Ctrl-C
    or a hangup for the group), SIGTERM back to its default (the parent ends workers with it), and on Linux SIGTERM
    from the kernel if the parent dies (PR_SET_PDEATHSIG), so no worker outlives it. The parent forks
    inside ``signals_deferred``: the worker starts with both signals held, and takes them only now,
    under these dispositions — not under the parent's handlers it inherited, which would raise
    KeyboardInterrupt in the worker and print its traceback. A worker forked from a thread other than
    the main one (a pool's worker-handler thread replacing a dead worker) gets no PR_SET_PDEATHSIG: the
    kernel sends it when the forking *thread* ends, which the handler does at the pool's terminate —
    the worker would die inside the pool's task-queue lock and that terminate would wait for ever."""
    for s in LEFT_TO_PARENT:
        signal.signal(s, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, set(HELD))
    _Signals.installed = False
    if not sys.platform.startswith("linux") or forked_off_main_thread():
        return
    try:
        import ctypes
        PR_SET_PDEATHSIG = 1
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM))
    except (OSError, AttributeError):
        return
    if parent is not None and os.getppid() != parent:  # the parent died before prctl took effect
        os._exit(1)


@contextmanager
def signals_deferred():
    """Hold SIGINT/SIGTERM/SIGHUP back while a group of renames completes, or while worker processes are
    forked (they start with both held, until their ``child_signals``); main thread only."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    with _masked(HELD):
        yield


@contextmanager
def _masked(signals):
    """``signals`` held in this thread's signal mask for the block; then the mask as it was."""
    old = signal.pthread_sigmask(signal.SIG_BLOCK, set(signals))
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def sigint_held():
    """Around a call into a native solver that installs its own SIGINT handler while it solves (OSQP,
    also the OSQP inside CasADi's sqpmethod). Such a solver takes a Ctrl-C itself and returns early as
    "interrupted"; Python's handler never sees the signal, so the Ctrl-C is lost and the run goes on with
    the cut-short solve. Here SIGINT is held (this thread's signal mask) for the call: one that arrives
    stays pending and reaches Python's handler as the solver returns (it puts back the handler it
    replaced), and the solve is the one it would have been. A solve of this project lasts milliseconds,
    so the Ctrl-C waits that long. A process-directed SIGINT can still reach the solver's handler
    through another thread that does not hold it: ``solver_took_sigint`` is for that case. Unlike
    ``signals_deferred`` it holds in any thread (a Dask worker solves in one) and leaves SIGTERM alone."""
    return _masked((signal.SIGINT,))


def solver_took_sigint(solver: str):
    """A native solver reports that it took a SIGINT itself (see ``sigint_held``): hand the signal to
    this process's SIGINT disposition, as if it had arrived now. The policy's handler or the loop's flag
    take it, and a default disposition ends the process. Then raise KeyboardInterrupt, since the solve
    was cut short. If this process ignores SIGINT, raise RuntimeError instead: the signal was meant to
    change nothing, yet it cut the solve short, and a result built on that solve would not be
    reproducible."""
    signal.raise_signal(signal.SIGINT)
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        raise RuntimeError(f"{solver} took a SIGINT that this process ignores and stopped its solve early; "
                           f"the result would not be reproducible")
    raise KeyboardInterrupt


class _Interrupt:
    requested = False


@contextmanager
def interrupts_deferred():
    """While the loop runs, SIGINT (and SIGTERM and SIGHUP, under interrupt_policy) only set a flag that the
    loop reads between steps: a KeyboardInterrupt raised inside a compiled kernel would surface as a
    SystemError. A flag still set when the block ends normally raises KeyboardInterrupt there, so a
    signal during the last steps is not lost. A signal the caller ignores, or a SIGTERM left at its
    default (a worker process), is left as it is."""
    flag = _Interrupt()
    if threading.current_thread() is not threading.main_thread():
        yield flag
        return

    def handler(signum, frame):
        if not _Signals.fired:
            flag.requested = True
        if _Signals.installed:
            _Signals.fired = True

    taken = [signal.SIGINT] if signal.getsignal(signal.SIGINT) is not signal.SIG_IGN else []
    taken += [s for s in HELD if s != signal.SIGINT and signal.getsignal(s) is _on_signal]
    previous = {s: signal.signal(s, handler) for s in taken}
    try:
        yield flag
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
    if flag.requested:   # a signal after the loop's last look at the flag (in its last steps): taken now
        raise KeyboardInterrupt


def progress_bar(total: int, progress: bool | None, unit: str = "step", **options):
    """A tqdm bar on stderr, or None: ``progress`` None means 'when stderr is a terminal'."""
    if progress is None:
        progress = sys.stderr.isatty()
    if not progress:
        return None
    from tqdm import tqdm
    tqdm.monitor_interval = 0   # no monitor thread: a run's look-ahead may fork workers (see fork_workers)
    return tqdm(total=total, unit=unit, file=sys.stderr, leave=False, **options)
