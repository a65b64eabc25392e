"""Files written whole or not at all: a temporary name beside the target, then a rename.

Every file the project writes that a reader or a resumed run may open while it is written (the
feature store's chunks and arrays, match links, a bank's JSON and ``CURRENT`` pointer,
``summary.json``, a generated sequence, its images and masks) goes through
:func:`atomic_path` — most through :func:`atomic_write` or :func:`write_json` on top of it — so
a reader never sees half a file and a kill leaves the last complete one in place. A folder
written as a whole (a bank version, a built PCD dataset) goes through :func:`atomic_dir`.
:func:`json_default` is the one fallback for NumPy values in JSON.

Temporary names are ``NAME.PID.tmp`` (``STEM.PID.tmp.EXT`` with ``keep_suffix``, for writers
that pick the format by extension): two processes never share one, and a cleaner that removes
leftovers globs ``*.tmp``.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO, Any

__all__ = ["atomic_dir", "atomic_path", "atomic_write", "json_default", "tmp_name", "write_json"]


def tmp_name(path: str | Path, *, keep_suffix: bool = False) -> Path:
    """The temporary name :func:`atomic_path` writes ``path`` under (this process's own)."""
    path = Path(path)
    if keep_suffix:
        return path.with_name(f"{path.stem}.{os.getpid()}.tmp{path.suffix}")
    return path.with_name(f"{path.name}.{os.getpid()}.tmp")


@contextlib.contextmanager
def atomic_path(path: str | Path, *, keep_suffix: bool = False) -> Iterator[Path]:
    """Yields a temporary path beside ``path``; renames it onto ``path`` when the block ends.

    For writers that want a file name rather than a file object (``open_memmap``,
    ``cv2.imwrite``, ``shutil.copyfile``). The temporary file is removed when the block raises.
    ``keep_suffix``: the temporary name ends in ``path``'s suffix (``cv2.imwrite`` reads it).
    """
    path = Path(path)
    tmp = tmp_name(path, keep_suffix=keep_suffix)
    try:
        yield tmp
        os.replace(tmp, path)  # the last write: nothing is touched after it
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write(
    path: str | Path,
    write: Callable[[IO[Any]], Any],
    *,
    fsync: bool = False,
    text: bool = False,
) -> Path:
    """Calls ``write(f)`` on a temporary file beside ``path``, then renames it onto ``path``.

    The temporary name carries the process id, so two processes writing the same file never
    share one; it is removed when ``write`` raises. ``fsync``: flush to disk before the rename
    (for files a resumed run trusts after a power loss). ``text``: ``f`` is a text file opened
    with ``newline=""`` (what ``csv.writer`` wants), else binary.
    """
    path = Path(path)
    with atomic_path(path) as tmp:
        with open(tmp, "w", newline="") if text else open(tmp, "wb") as f:
            write(f)
            if fsync:
                f.flush()
                os.fsync(f.fileno())
    return path


@contextlib.contextmanager
def atomic_dir(path: str | Path, *, replace: bool = False) -> Iterator[Path]:
    """Yields a fresh, empty temporary folder beside ``path``; renames it onto ``path`` at the end.

    A reader sees either no ``path`` (or the old one) or the whole folder. The temporary folder
    is removed when the block raises. ``replace``: an existing ``path`` is removed first (a
    stale build); otherwise the rename fails when ``path`` exists and is not empty, so a folder
    written by someone else is never replaced.
    """
    path = Path(path)
    tmp = tmp_name(path)
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        yield tmp
        if replace:
            shutil.rmtree(path, ignore_errors=True)
        os.rename(tmp, path)  # the last write: nothing is touched after it
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def json_default(x: Any) -> Any:
    """JSON for NumPy scalars and arrays and tuples; anything else as its ``str``."""
    import numpy as np

    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, tuple):
        return list(x)
    return str(x)


def write_json(
    path: str | Path, obj: Any, *, indent: int = 2, fsync: bool = False, **kwargs: Any
) -> Path:
    """``obj`` as JSON at ``path``, written atomically (:func:`atomic_write`); ``kwargs`` go to
    ``json.dumps`` (``sort_keys`` ...)."""
    text = json.dumps(obj, indent=indent, default=json_default, **kwargs)
    return atomic_write(path, lambda f: f.write(text.encode()), fsync=fsync)
