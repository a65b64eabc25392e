"""Files written whole or not at all: a temporary name beside the target, then a rename.

Every file the project writes that a reader or a resumed run may open while it is written (the
feature store's chunks, match links, a bank's JSON, ``summary.json``, a generated sequence)
goes through :func:`atomic_write`, so a reader never sees half a file and a kill leaves the last
complete one in place. :func:`json_default` is the one fallback for NumPy values in JSON.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

__all__ = ["atomic_write", "json_default", "write_json"]


def atomic_write(path: str | Path, write: Callable[[IO[bytes]], Any], *, fsync: bool = False):
    """Calls ``write(f)`` on a temporary file beside ``path``, then renames it onto ``path``.

    The temporary name carries the process id, so two processes writing the same file never
    share one; it is removed when ``write`` raises. ``fsync``: flush to disk before the rename
    (for files a resumed run trusts after a power loss).
    """
    path = Path(path)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            write(f)
            if fsync:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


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


def write_json(path: str | Path, obj: Any, *, indent: int = 2, **kwargs: Any) -> Path:
    """``obj`` as JSON at ``path``, written atomically (:func:`atomic_write`)."""
    text = json.dumps(obj, indent=indent, default=json_default, **kwargs)
    return atomic_write(path, lambda f: f.write(text.encode()))
