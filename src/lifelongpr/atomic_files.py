"""Atomic file writing, the one way the package writes a file that a reader may open meanwhile.

Every file goes to a temporary name in its own folder, is flushed to disk, then renamed over the
target (``os.replace``, atomic on POSIX and Windows): a reader sees the old file or the new one,
never half of one, and a crash or a full disk leaves the old file as it was.

The temporary file is created by ``tempfile.mkstemp``, which gives it mode 0600 whatever the
umask; the finished file gets the mode a plain ``open(path, "w")`` would give it (0666 less the
umask), so that data sets, results and checkpoints written on a shared machine can be read by
the others there as any other file can.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import threading
from pathlib import Path
from typing import IO, Callable, Iterator, Optional, Union

from .errors import DataError

PathLike = Union[str, os.PathLike]

_umask_lock = threading.Lock()


def new_file_mode() -> int:
    """The permission bits ``open()`` gives a new file in this process: 0666 less the umask."""
    with _umask_lock:  # the umask can only be read by setting it: put it back at once
        mask = os.umask(0o022)
        os.umask(mask)
    return 0o666 & ~mask


@contextlib.contextmanager
def atomic_open(path: PathLike, mode: str = "wb",
                before_replace: Optional[Callable[[], None]] = None) -> Iterator[IO]:
    """Open a temporary file beside ``path``; when the block ends without an error it replaces
    ``path`` atomically (``before_replace``, when given, runs just before the rename).

    On any error the temporary file is removed and ``path`` (if it existed) is untouched; an
    OSError without a file name is raised again naming ``path``.
    """
    if mode not in ("wb", "w"):
        raise ValueError(f"atomic_open: mode must be 'wb' or 'w', got {mode!r}")
    target = Path(path)
    folder = target.parent if str(target.parent) else Path(".")
    if not folder.is_dir():
        raise DataError(f"{target}: folder {folder} does not exist")
    fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=folder)
    try:
        with os.fdopen(fd, mode, **({} if "b" in mode else {"encoding": "utf-8", "newline": ""})) as handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        os.chmod(tmp_name, new_file_mode())
        if before_replace is not None:
            before_replace()
        os.replace(tmp_name, target)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp_name)
        if isinstance(exc, OSError) and exc.filename is None:  # name the file in the message
            raise OSError(exc.errno, exc.strerror, str(target)) from exc
        raise


def atomic_write_bytes(path: PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_open`)."""
    with atomic_open(path, "wb") as handle:
        handle.write(data)
