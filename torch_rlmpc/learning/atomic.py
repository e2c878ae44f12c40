"""Atomic file writes: a temporary file in the same folder, fsync, rename; nothing torn is left."""
from __future__ import annotations

import os
import tempfile
from typing import Callable

_UMASK = os.umask(0)
os.umask(_UMASK)


def atomic_write(path: str, write: Callable[[object], None], binary: bool = True) -> str:
    """Write ``path`` atomically: ``write(fh)`` into a temporary file in the same folder, fsync,
    rename. The temporary file is removed on any error (a full disk included)."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix="-" + os.path.basename(path), dir=folder)
    try:
        os.chmod(tmp, 0o666 & ~_UMASK)     # mkstemp's 0600 would hide the results from the group
        with os.fdopen(fd, "wb" if binary else "w", **({} if binary else {"newline": ""})) as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(exc, OSError) and exc.filename is None:   # a write or fsync: say which file
            raise OSError(exc.errno, exc.strerror or str(exc), path) from exc
        raise
    return path
