"""File formats: hloc's h5 files and pairs lists, COLMAP models, checkpoints.

Every writer here is atomic: it writes a temporary file beside the target and renames it
on success, so a crash never leaves a half-written file under the final name.
"""
import contextlib
import os
import shutil
import tempfile
from pathlib import Path


@contextlib.contextmanager
def atomic_write(path, copy_existing=False):
    """Yield a temporary path beside ``path``; rename it to ``path`` if the block succeeds.

    With ``copy_existing`` the temporary file starts as a copy of ``path`` (for appending).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp)
    try:
        if copy_existing and path.exists():
            shutil.copyfile(path, tmp)
        else:
            tmp.unlink()
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


@contextlib.contextmanager
def exclusive(paths, timeout=None, poll=1.0):
    """Hold an exclusive lock on each of ``paths`` (a hidden ``.NAME.lock`` file beside it) for the block.

    For read-modify-write cycles that span several atomic writes (match_dense): a second process waits, saying
    which file and process it waits for, and sees the first one's results once it gets the lock. ``timeout``
    seconds (None: wait forever) then raise a TimeoutError naming the file. Temporary files of an atomic write
    that a killed process left beside a locked path are removed.
    """
    import fcntl
    import time

    from .. import logger  # the package's logger, defined before any submodule is imported
    handles = []
    try:
        for path in sorted({Path(p).resolve() for p in paths}):  # one order for every process: no deadlock
            path.parent.mkdir(parents=True, exist_ok=True)
            handle = open(path.with_name(f".{path.name}.lock"), "a+")
            handles.append(handle)
            start, told = time.monotonic(), False
            while True:
                try:
                    fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    break
                except BlockingIOError:
                    handle.seek(0)
                    holder = handle.read().strip() or "another process"
                    if timeout is not None and time.monotonic() - start >= timeout:
                        waited = f"; gave up after {timeout:.0f} s" if timeout else ""
                        raise TimeoutError(f"{path} is being written by {holder}{waited}.")
                    if not told:
                        logger.info("Waiting for %s, which %s is writing", path, holder)
                        told = True
                    time.sleep(poll)
            handle.seek(0)
            handle.truncate()
            handle.write(f"process {os.getpid()}")
            handle.flush()
            for stale in path.parent.glob(f".{path.name}.*.tmp"):
                stale.unlink(missing_ok=True)
        yield
    finally:
        for handle in handles:
            handle.close()  # closing releases the lock
