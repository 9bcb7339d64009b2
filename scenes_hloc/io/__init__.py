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
