"""numba's disk cache is keyed on every kernel module's source (ergoplan/__init__.py): a kernel calling one in
another module must not keep a stale compiled copy after that module changes."""
from __future__ import annotations

import hashlib
import os
import re
from pathlib import Path

import ergoplan

PACKAGE = Path(ergoplan.__file__).resolve().parent


def test_every_module_with_a_kernel_is_hashed():
    with_kernels = {str(p.relative_to(PACKAGE)) for p in PACKAGE.rglob("*.py")
                    if re.search(r"^\s*@njit\b", p.read_text(), re.MULTILINE)}
    assert with_kernels == set(ergoplan.KERNEL_SOURCES)


def test_the_cache_folder_is_named_by_the_kernel_sources_hash():
    digest = hashlib.sha256(b"".join((PACKAGE / n).read_bytes() for n in ergoplan.KERNEL_SOURCES)).hexdigest()
    folder = ergoplan._numba_cache_dir()
    assert Path(folder).name == f"numba-{digest[:16]}"
    if "NUMBA_CACHE_DIR" not in os.environ or os.environ["NUMBA_CACHE_DIR"] == folder:
        from numba.core import config
        assert config.CACHE_DIR == folder            # numba read it: it was set before numba was imported


def test_the_temporary_cache_folder_is_private_and_a_shared_one_is_not_trusted(tmp_path, monkeypatch):
    """The last resort for numba's cache (no writable package or home): ``ergoplan-<uid>`` in the temporary
    directory, made 0700; one that exists writable by others (anyone could have made it in a shared /tmp,
    and numba loads what is cached there as code) is passed over for a new private folder."""
    import stat
    import tempfile

    import ergoplan

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    made = ergoplan._private_temp_folder()
    assert made == tmp_path / f"ergoplan-{os.getuid()}"
    assert stat.S_IMODE(made.stat().st_mode) == 0o700
    assert ergoplan._private_temp_folder() == made          # its own folder, used again
    made.chmod(0o777)
    other = ergoplan._private_temp_folder()
    assert other != made and other.parent == tmp_path and stat.S_IMODE(other.stat().st_mode) == 0o700
