"""Opening and creating files without following links, blocking on FIFOs or writing through anything planted
at a target; placing an upload by hard link or copy."""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import stat
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

from . import errors
from .culprit import Culprit

CHUNK = 1 << 20
"""Copy size; also the slack granted past an archive member's declared size."""


@contextlib.contextmanager
def open_regular(path: Path, who: Culprit) -> Iterator[BinaryIO]:
    """Open a regular file for reading without following a symlink (O_NOFOLLOW) or blocking on a FIFO."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
    except FileNotFoundError:
        raise who.error(errors.NOT_FOUND, "the file is missing") from None
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise who.error(errors.UNREADABLE, "is a symbolic link, not a regular file") from None
        raise
    with os.fdopen(fd, "rb") as f:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise who.error(errors.UNREADABLE, "is not a regular file")
        yield f


def create_file(target: Path) -> BinaryIO:
    # O_EXCL|O_NOFOLLOW: never write through anything already at the target, whatever planted it.
    fd = os.open(target, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
    os.fchmod(fd, 0o644)  # the mode above is filtered by the umask; the worker must be able to read the file
    return os.fdopen(fd, "wb")


def place_file(src: Path, target: Path, who: Culprit) -> int:
    # A link shares the upload's inode and so its mode: only link when that already is the mode a copy would get.
    if stat.S_IMODE(os.lstat(src).st_mode) == 0o644:
        try:
            os.link(src, target, follow_symlinks=False)
            return os.lstat(target).st_size
        except OSError:
            pass  # another filesystem, or hard links not permitted: copy instead
    with open_regular(src, who) as f_in, create_file(target) as f_out:
        shutil.copyfileobj(f_in, f_out, CHUNK)
        return f_out.tell()
