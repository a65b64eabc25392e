"""A/B of two SVM-bank solvers and the scikit-learn peer, side by side in one process.

This VM's speed moves by ±30 % within minutes, so two ``bench_svm`` runs minutes apart do not
compare solvers well. This script loads another version of ``placechange_jax/ops/svm.py`` (e.g.
from ``git worktree add /tmp/base <rev>``) beside the installed one and times both, interleaved
(which one goes first alternates), on the same data, then the peer once::

    git worktree add /tmp/base 1e3f5bc4
    .venv/bin/python -m experiments.ab_svm --base /tmp/base/placechange_jax/ops/svm.py \\
        --places 1731 --points 1000

Data as in ``bench_svm`` (unit-norm SIFT-like places), C = 1 (SVMlight's default for unit vectors,
what the benchmark's ``svmlight_c`` gives). Prints one line per solver (median and min wall time,
sweeps (median, max), speedup over the peer, the worst per-place objective ratio to the peer),
then the median and quartiles of the per-repeat time ratio ours/base: the steadiest figure here.
"""

from __future__ import annotations

import argparse
import importlib.util
import time

import jax
import jax.numpy as jnp
import numpy as np

from experiments.bench_svm import _peer_fit, make_places
from experiments.benchutil import time_interleaved
from placechange_jax.ops import svm as ours


def _load(path: str):
    spec = importlib.util.spec_from_file_location("svm_base", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", required=True, help="path of the other ops/svm.py")
    ap.add_argument("--places", type=int, default=256)
    ap.add_argument("--points", type=int, default=2048)
    ap.add_argument("--dim", type=int, default=128)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument(
        "--threads", type=int, default=None, help="place slices (default: ops.svm.default_slices)"
    )
    ap.add_argument("--no-peer", action="store_true")
    args = ap.parse_args()

    p, n = args.places, args.points
    x, y = make_places(jax.random.PRNGKey(0), p, n, args.dim)
    mask = jnp.ones((p, n), bool)
    solvers = {"base": _load(args.base), "ours": ours}
    fits = {
        k: (
            lambda m=m: m.train_svm_bank_threaded(
                x, y, mask, 1.0, threads=args.threads, return_info=True
            )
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
