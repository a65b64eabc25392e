"""The project's error base class and the one-line error boundary of its console scripts.

Every error the project raises for bad input or settings (``DatasetError``, ``ConfigError``,
``FeatureError``, ``PipelineError``, ``BankError``, ``ReportError``) derives from
:class:`PlacechangeError`; its message names the file, row or setting. At a console script's
boundary such an error prints as one line, ``<prog>: error: <message>``, on stderr and the
script exits with status 2; ``HYDRA_FULL_ERROR=1`` shows the traceback instead. Any other
exception is a bug and keeps its traceback (exit status 1).

A Hydra script uses both decorators: :func:`job_boundary` on the task function (under
``@hydra.main``), so one failing job of a multirun prints its line and the sweep goes on, and
:func:`script_boundary` on the console-script entry point, which exits 2 once Hydra returns if
any job failed. A plain (argparse) script needs only :func:`script_boundary`.
"""

from __future__ import annotations

import functools
import os
import sys
from collections.abc import Callable
from typing import Any, TypeVar

__all__ = [
    "EXIT_STATUS",
    "BankDamaged",
    "BankError",
    "ConfigError",
    "DatasetError",
    "DistributedError",
    "FeatureError",
    "PipelineError",
    "PlacechangeError",
    "QueriesCsvError",
    "ReportError",
    "job_boundary",
    "one_line",
    "script_boundary",
]

EXIT_STATUS = 2  # a reported error (bad input or setting); 1 stays Python's "crashed"

F = TypeVar("F", bound=Callable[..., Any])

_jobs: dict[str, Any] = {"run": 0, "failed": []}  # Hydra jobs of this process; failed labels


class PlacechangeError(Exception):
    """Base of the project's own errors: bad input or settings, the message names which."""


class ConfigError(PlacechangeError, ValueError):
    """An out-of-range or inconsistent setting; the message names the setting."""


class DatasetError(PlacechangeError, ValueError):
    """Bad dataset input; the message names the file, row, column or frame."""


class FeatureError(PlacechangeError, ValueError):
    """Feature extraction failed; the message names the file, frame or setting."""


class PipelineError(PlacechangeError, RuntimeError):
    """A stage cannot go on (empty place, no queries ...); the message says which and why."""


class BankError(PlacechangeError, RuntimeError):
    """A missing, half-written or inconsistent checkpoint; the message names the path."""


class BankDamaged(BankError):
    """A bank file that cannot be read as written (truncated, emptied, its bytes corrupted)."""


class QueriesCsvError(PlacechangeError, ValueError):
    """A ``queries.csv`` that cannot be read; the message names the file, line and column."""


class ReportError(PlacechangeError, ValueError):
    """Bad report input; the message names the folder, file, row or setting."""


class DistributedError(PlacechangeError, RuntimeError):
    """``jax.distributed`` could not start; the message names the ``compute.*`` settings."""


def full_error() -> bool:
    """Whether the user asked for tracebacks (Hydra's ``HYDRA_FULL_ERROR=1``)."""
    return os.environ.get("HYDRA_FULL_ERROR", "") not in ("", "0")


def one_line(prog: str, error: BaseException, where: str = "") -> str:
    """``<prog>: error: [<where>: ]<message>`` with the message's lines joined."""
    message = " ".join(str(error).split()) or type(error).__name__
    return f"{prog}: error: {where + ': ' if where else ''}{message}"


def _job_label() -> str:
    """``job N (overrides)`` inside a Hydra multirun, else ``""``."""
    try:
        from hydra.core.hydra_config import HydraConfig
        from hydra.types import RunMode

        hc = HydraConfig.get()
    except (ImportError, ValueError):  # not inside a Hydra job
        return ""
    if hc.mode != RunMode.MULTIRUN:
        return ""
    return f"job {hc.job.num} ({','.join(hc.overrides.task)})"


def job_boundary(prog: str) -> Callable[[F], F]:
    """Decorates a Hydra task function: a :class:`PlacechangeError` prints one line and the job
    returns None (recorded as failed for :func:`script_boundary`), so a multirun runs its other
    jobs. With ``HYDRA_FULL_ERROR=1`` the error propagates to Hydra, which prints the trace.
    """

    def wrap(fn: F) -> F:
        @functools.wraps(fn)
        def task(*args, **kwargs):
            _jobs["run"] += 1
            try:
                return fn(*args, **kwargs)
            except PlacechangeError as e:
                if full_error():
                    raise
                label = _job_label()
                print(one_line(prog, e, label), file=sys.stderr, flush=True)
                _jobs["failed"].append(label)
                return None

        return task  # type: ignore[return-value]

    return wrap


def script_boundary(prog: str) -> Callable[[F], F]:
    """Decorates a console script's entry point: a :class:`PlacechangeError` escaping it, or a
    Hydra job that failed under :func:`job_boundary`, ends the process with one line on stderr
    and exit status 2 (a multirun ends with one more line: how many of its jobs failed).
    """

    def wrap(fn: F) -> F:
        @functools.wraps(fn)
        def script(*args, **kwargs):
            _jobs["run"], _jobs["failed"] = 0, []
            try:
                result = fn(*args, **kwargs)
            except PlacechangeError as e:
                if full_error():
                    raise
                print(one_line(prog, e), file=sys.stderr, flush=True)
                raise SystemExit(EXIT_STATUS) from None
            failed = _jobs["failed"]
            if not failed:
                return result
            if any(failed):  # a multirun: the count after the jobs' own lines
                names = ", ".join(label.split(" (")[0] for label in failed)
                print(f"{prog}: error: {len(failed)} of {_jobs['run']} jobs failed ({names})",
                      file=sys.stderr, flush=True)  # fmt: skip
            raise SystemExit(EXIT_STATUS)

        return script  # type: ignore[return-value]

    return wrap
