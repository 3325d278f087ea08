"""Atomic file output: a partial or failed write never replaces a good file.

Every product qpsfly writes for a user (map.npz, plan.json, WPL, .plan, synthetic LAS) goes
through :func:`atomic_output`: the data is written to a temporary file in the destination's
directory, given the mode ``open(path, "w")`` would have given, and renamed onto the
destination only when complete. Only regular files (or new names) are replaced that way: a
destination that exists and is something else -- a device such as ``/dev/stdout`` or
``/dev/full``, a FIFO -- is written in place, as ``open(path, "w")`` would, so it stays what
it is. Failures become one-line errors of the caller's area.
"""

from __future__ import annotations

import os
import stat
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from qpsfly.errors import QpsflyError

__all__ = ["atomic_output", "write_text_atomic"]


def _default_file_mode() -> int:
    """0o666 minus the umask (mkstemp alone gives 0600)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return 0o666 & ~mask


def _is_special(path: Path) -> bool:
    """An existing destination that is neither a regular file nor a directory."""
    try:
        st = os.stat(path)
    except OSError:
        return False
    return not (stat.S_ISREG(st.st_mode) or stat.S_ISDIR(st.st_mode))


@contextmanager
def atomic_output(path: str | Path, error: type[QpsflyError] = QpsflyError,
                  what: str = "file") -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success it replaces ``path``.

    The temporary file keeps ``path``'s suffix (laspy picks LAZ compression from it).
    An OSError while writing or renaming raises ``error("<path>: cannot write <what> (...)")``;
    the temporary file is removed whatever happens.
    """
    path = Path(path)
    directory = path.parent if str(path.parent) else Path(".")
    if not directory.is_dir():
        raise error(f"{path}: directory {directory} does not exist")
    if _is_special(path):
        try:
            yield path
        except OSError as exc:
            raise error(f"{path}: cannot write {what} ({exc.strerror or exc})") from None
        return
    try:
        fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=path.suffix or ".tmp",
                                    dir=directory)
    except OSError as exc:
        raise error(f"{path}: cannot write {what} ({exc.strerror or exc})") from None
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        os.chmod(tmp, _default_file_mode())
        os.replace(tmp, path)
    except OSError as exc:
        raise error(f"{path}: cannot write {what} ({exc.strerror or exc})") from None
    finally:
        if tmp.exists():
            tmp.unlink()


def write_text_atomic(path: str | Path, text: str, error: type[QpsflyError] = QpsflyError,
                      what: str = "file") -> Path:
    """Write ``text`` to ``path`` through :func:`atomic_output`."""
    with atomic_output(path, error, what) as tmp:
        tmp.write_text(text)
    return Path(path)
