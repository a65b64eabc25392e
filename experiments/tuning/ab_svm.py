"""Run: ``python -m experiments.tuning.ab_svm --base /tmp/base/placechange_jax/ops/svm`` (~1 min).

A/B of two SVM-bank solvers and the scikit-learn peer, side by side in one process (about a
minute at the default 256 × 2,048 with 3 repeats on a 2-core CPU, several at ``--places 1731``:
each solver compiles, then runs 4 times, and the peer fits once). This VM's speed moves by ±30 % within minutes, so two ``bench_svm`` runs minutes
apart do not compare solvers well. This script loads another version of the solver (the
``placechange_jax/ops/svm`` package folder of e.g. ``git worktree add /tmp/base <rev>``, or an old
single-file ``ops/svm.py``) beside the installed one and times both, interleaved (which one goes
first alternates), on the same data, then the peer once::

    git worktree add /tmp/base <rev>
    .venv/bin/python -m experiments.tuning.ab_svm --base /tmp/base/placechange_jax/ops/svm \\
        --places 1731 --points 1000

Data as in ``bench_svm`` (unit-norm SIFT-like places), C = 1 (SVMlight's default for unit vectors,
what the benchmark's ``svmlight_c`` gives). Prints one line per solver (median and min wall time,
sweeps (median, max), speedup over the peer, the worst per-place objective ratio to the peer),
then the median and quartiles of the per-repeat time ratio ours/base: the steadiest figure here.
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from experiments.benchutil import time_interleaved
from experiments.tuning.bench_svm import _peer_fit, make_places
from placechange_jax.ops import svm as ours
from placechange_jax.runtime.spread import slice_args, thread_place_slices


def _load(path: str):
    """The solver at ``path`` as module ``svm_base``: a package folder or a single ``svm.py``.

    A package's own modules import each other relatively, so they load as ``svm_base.*`` too;
    what they import absolutely (``placechange_jax.runtime.spread``) is the installed one.
    """
    folder = Path(path)
    if folder.is_dir():
        spec = importlib.util.spec_from_file_location(
            "svm_base", folder / "__init__.py", submodule_search_locations=[str(folder)]
        )
    else:
        spec = importlib.util.spec_from_file_location("svm_base", folder)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["svm_base"] = mod  # before exec: its relative imports look it up
    spec.loader.exec_module(mod)
    return mod


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--base", required=True, help="the other ops/svm package folder (or an old ops/svm.py)"
    )
    ap.add_argument("--places", type=int, default=256)
    ap.add_argument("--points", type=int, default=2048)
    ap.add_argument("--dim", type=int, default=128)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument(
        "--threads",
        type=int,
        default=None,
        help="place slices (default: runtime.spread.default_slices)",
    )
    ap.add_argument("--no-peer", action="store_true")
    args = ap.parse_args()

    p, n = args.places, args.points
    x, y = make_places(jax.random.PRNGKey(0), p, n, args.dim)
    mask = jnp.ones((p, n), bool)
    solvers = {"base": _load(args.base), "ours": ours}
    fits = {
        k: (
            lambda m=m: thread_place_slices(
                functools.partial(m.train_svm_bank, return_info=True),
                slice_args(x, y, mask, 1.0),
                p,
                args.threads,
            )  # fmt: skip
        )
        for k, m in solvers.items()
    }
    # a warm-up run each (compiles), then rounds alternating which solver goes first
    times, results = time_interleaved(fits, repeats=args.repeats)

    peer_s = peer_obj = None
    if not args.no_peer:
        t = time.perf_counter()
        pw, pb = _peer_fit(np.asarray(x), np.asarray(y), 1.0)
        peer_s = time.perf_counter() - t
        peer = ours.SVMParams(jnp.asarray(pw), jnp.asarray(pb))
        peer_obj = np.asarray(ours.svm_objective(peer, x, y, mask, 1.0))

    for k, (params, info) in results.items():
        med = float(np.median(times[k]))
        ep = np.asarray(info.epochs)
        line = (
            f"{k}: P={p} N={n} median {med:.3f} s (min {min(times[k]):.3f}), "
            f"sweeps median {np.median(ep):.0f} max {ep.max()}"
        )
        if peer_s is not None:
            obj = np.asarray(ours.svm_objective(params, x, y, mask, 1.0))
            line += f" | peer {peer_s:.2f} s: {peer_s / med:.2f}x, objective/peer max {(obj / peer_obj).max():.4f}"
        print(line, flush=True)
    ratio = np.asarray(times["ours"]) / np.asarray(times["base"])  # paired, run by run
    q25, med, q75 = np.quantile(ratio, [0.25, 0.5, 0.75])
    print(
        f"ours/base time, paired by repeat: median {med:.3f} (IQR {q25:.3f}-{q75:.3f})", flush=True
    )


if __name__ == "__main__":
    main()
