"""The suite's lock on numba's cache writes (``conftest.locked_cache_writes``): two saves of different
signatures of one kernel at once keep both, each with its own data. Without the lock the same interleaving
loses one of them, so the test's timing does make the saves overlap."""
from __future__ import annotations

import threading
import time

from numba.core.caching import IndexDataCacheFile


def _save_both_at_once(tmp_path, save) -> IndexDataCacheFile:
    """Two threads, each saving its own key through ``save`` on its own cache-file object of one kernel,
    each pausing after it has read the index (as a compile in another worker would, between numba's read
    and its write). Returns a fresh object to read the result."""
    class Slow(IndexDataCacheFile):
        def _load_index(self):
            overloads = super()._load_index()
            time.sleep(0.2)
            return overloads

    tmp_path.mkdir()
    errors = []

    def one(key, data):
        try:
            save(Slow(str(tmp_path), "kernel-1", "stamp"), key, data)
        except Exception as exc:   # pragma: no cover - the assertion below reports it
            errors.append(exc)

    threads = [threading.Thread(target=one, args=(k, d)) for k, d in ((("sig", "a"), "code of a"),
                                                                     (("sig", "b"), "code of b"))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=30)
    assert not errors and not any(t.is_alive() for t in threads)
    return IndexDataCacheFile(str(tmp_path), "kernel-1", "stamp")


def test_two_saves_at_once_keep_both_signatures_under_the_lock(tmp_path):
    cache = _save_both_at_once(tmp_path / "locked", IndexDataCacheFile.save)
    assert cache.load(("sig", "a")) == "code of a"
    assert cache.load(("sig", "b")) == "code of b"


def test_without_the_lock_the_same_saves_lose_one(tmp_path):
    unlocked = IndexDataCacheFile.save.__wrapped__   # numba's own
    cache = _save_both_at_once(tmp_path / "unlocked", unlocked)
    found = [cache.load(("sig", s)) for s in "ab"]
    # both took data file 1: the index keeps one key, and the data file the later writer's code (which may
    # be the other key's)
    assert found.count(None) == 1, found


def test_the_lock_is_taken_once_per_process_and_thread():
    """conftest.py is imported again by the tests' ``from conftest import …``: the save is wrapped once, and
    the lock taken again inside itself (a save within a save) does not wait for itself."""
    from conftest import cache_lock

    save = IndexDataCacheFile.save
    assert getattr(save, "suite_locked", False) and not getattr(save.__wrapped__, "suite_locked", False)
    done = []

    def nested():
        with cache_lock():
            with cache_lock():
                done.append(True)

    t = threading.Thread(target=nested)
    t.start()
    t.join(timeout=10)
    assert done == [True] and not t.is_alive()
