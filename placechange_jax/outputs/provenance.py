"""What produced a result: the code's git commit, the library versions, the devices and CPU.

``provenance()`` is recorded under ``"provenance"`` in every ``summary.json`` so that a number in
a table can be traced to the commit (and whether the tree had uncommitted changes), the
jax / jaxlib / opencv / numpy / flax / optax / python versions, and the machine it ran on (its
CPU by name and by family, model number and L2, which tell apart hosts of one name).
Nothing here raises: what cannot be found is recorded as ``None`` with the reason beside it.
"""

from __future__ import annotations

import os
import platform
import subprocess
from collections import Counter
from importlib import metadata
from pathlib import Path
from typing import Any

__all__ = ["cpu_id", "cpu_model", "cpu_text", "devices", "git_state", "provenance", "versions"]

PACKAGE_DIR = Path(__file__).resolve().parents[1]  # placechange_jax/, which holds __init__.py

_LIBRARIES = ("jax", "jaxlib", "numpy", "flax", "optax")


def _git(args: list[str], cwd: Path) -> str:
    done = subprocess.run(
        ["git", *args], cwd=cwd, capture_output=True, text=True, timeout=10, check=True
    )
    return done.stdout.strip()


def git_state(directory: str | Path = PACKAGE_DIR) -> dict[str, Any]:
    """The git commit of ``directory``'s checkout and whether its tree is dirty.

    Args:
      directory: a folder of the package's source (default: this package's own).

    Returns:
      ``{"commit": sha, "dirty": bool}``; ``{"commit": None, "dirty": None, "error": why}`` when
      ``directory`` holds no tracked ``__init__.py`` of a git checkout (or git is missing).
    """
    cwd = Path(directory)
    try:
        # the package must be tracked there: an installed copy inside some other repository
        # (a virtualenv in a checkout) is not that repository's code
        _git(["ls-files", "--error-unmatch", "__init__.py"], cwd)
        commit = _git(["rev-parse", "HEAD"], cwd)
        # tracked changes only: untracked run outputs beside the code do not make it dirty
        dirty = bool(_git(["status", "--porcelain", "--untracked-files=no"], cwd))
    except (OSError, subprocess.SubprocessError) as e:
        why = getattr(e, "stderr", None) or str(e)
        return {"commit": None, "dirty": None, "error": f"not a git checkout: {why.strip()}"}
    return {"commit": commit, "dirty": dirty}


def versions() -> dict[str, str | None]:
    """Installed versions of the libraries behind a number (None when one is not installed)."""
    found: dict[str, str | None] = {"python": platform.python_version()}
    for name in _LIBRARIES:
        try:
            found[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            found[name] = None
    try:
        import cv2  # its wheel has several names; the module knows its own version

        found["opencv"] = cv2.__version__
    except ImportError:
        found["opencv"] = None
    return found


def devices() -> list[dict[str, Any]]:
    """JAX's devices grouped by (platform, kind): ``[{"platform", "kind", "count"}, ...]``."""
    import jax

    groups = Counter((d.platform, d.device_kind) for d in jax.devices())
    return [{"platform": p, "kind": k, "count": n} for (p, k), n in sorted(groups.items())]


def _cpuinfo(cpuinfo: str | Path) -> list[tuple[str, str]]:
    """``/proc/cpuinfo``'s lines as stripped ``(key, value)`` pairs (``("", "")``: a blank line,
    which ends a processor's block); [] where it cannot be read."""
    try:
        text = Path(cpuinfo).read_text(errors="replace")
    except OSError:
        return []
    return [
        (k.strip(), v.strip()) for k, _, v in (line.partition(":") for line in text.splitlines())
    ]


def cpu_model(cpuinfo: str | Path = "/proc/cpuinfo") -> str | None:
    """The CPU's model name from ``/proc/cpuinfo``; ``platform.processor()`` where it is absent."""
    names = ("model name", "Model", "Hardware")  # x86; ARM boards give the last two, at the end
    found = next((v for k, v in _cpuinfo(cpuinfo) if k in names and v), None)
    return found or platform.processor() or platform.machine() or None


def cpu_id(
    cpuinfo: str | Path = "/proc/cpuinfo", caches: str | Path = "/sys/devices/system/cpu/cpu0/cache"
) -> dict[str, str | None]:
    """What tells two hosts of one model name apart (a VM's "AMD EPYC" covers generations whose
    matmul rates differ 2×): the first CPU's ``cpu family`` and ``model`` numbers (x86) and its
    L2 cache size, None where the system does not say."""
    found: dict[str, str] = {}
    for key, value in _cpuinfo(cpuinfo):
        if not key and found:
            break  # the first processor's block only
        if key in ("cpu family", "model") and value:
            found.setdefault(key, value)
    l2 = None
    for index in sorted(Path(caches).glob("index*")):
        try:
            if (index / "level").read_text().strip() == "2":
                l2 = (index / "size").read_text().strip()
                break
        except OSError:
            continue
    return {"family": found.get("cpu family"), "model_id": found.get("model"), "l2": l2}


def cpu_text(cpu: dict[str, Any]) -> str:
    """One line for a CPU as :func:`provenance` records it (``cpu`` may lack any key): its model
    name, then its family, model number and L2 where known, then its cores where known."""
    ident = [f"{name} {cpu[key]}" for key, name in (("family", "family"), ("model_id", "model"),
             ("l2", "L2")) if cpu.get(key)]  # fmt: skip
    text = f"{cpu.get('model') or 'unknown CPU'}" + (f" ({', '.join(ident)})" if ident else "")
    return text + (f", {cpu['cores']} cores" if cpu.get("cores") else "")


def provenance() -> dict[str, Any]:
    """Everything above in one JSON-ready dict, as ``summary.json`` records it."""
    return {
        "git": git_state(),
        "versions": versions(),
        "devices": devices(),
        "cpu": {"model": cpu_model(), "cores": os.cpu_count(), **cpu_id()},
        "platform": platform.platform(),
    }
