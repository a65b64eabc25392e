"""Run: ``python -m experiments.tuning.bench_svm [--quick]`` (about 3-5 minutes; --quick seconds).

SVM-bank benchmark rows: ours vs a scikit-learn ``LinearSVC`` loop. Ours =
``train_svm_bank_threaded``: one compiled dual-CD call per slice of places, a slice per core, each
dispatched from its own thread (``runtime.spread``, what ``placechange`` does on one device), with
the solver's defaults (16-place cache blocks; four full sweeps, then working-set phases). Timed
beside it in the same rounds (issue 31): ``train_svm_bank_sharded``, one compiled call with the
place axis sharded over one JAX CPU device per core (``runtime.shard.one_cpu_device_per_core``,
then ``runtime.shard.shard_places``: ``shard_map``, each device solving its own share; what
``compute.shard=auto`` does with several devices). It gives the same bits and, on this 2-core VM
under load, was slower than the threads on these banks (``docs/benchmarks.md``). (Until issue 22
the rows were timed in a pool of worker processes pinned one per core, since removed:
``docs/notes/worker-pool.md``.)

``experiments/bench_ops.py`` imports :func:`case_svm_256` and :func:`case_svm_1731` and prints
them in its table. Data: per place, two overlapping classes of L2-normalised non-negative 128-d
vectors (SIFT-like: ``max(0, base ± δ/2 + noise)`` normalised; ~82 % linearly separable), C =
SVMlight's default ``1 / mean(x·x)`` (= 1 for unit vectors). The peer is scikit-learn's
``LinearSVC(loss="hinge", dual=True, C=C)`` with its default ``tol=1e-4`` and ``max_iter=1000``,
one place after the other; the objective of both is :func:`svm_objective` (liblinear's, with the
regularised intercept). Timing: five rounds, each running ours and the peer once, the order
alternating (``benchutil.time_interleaved``), after a compile run of ours and a one-place fit
of the peer; ``ours_s`` / ``peer_s`` are the medians, and the notes give the median speedup
per round (this VM's speed drifts by tens of percent within minutes). ``agree`` = our
objective ≤ 1.01 × the peer's on every place (the
issue's target); the minimum per-place agreement of the decision-value signs is in ``notes``.
"""

from __future__ import annotations

import argparse
import functools
import inspect
import json
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from experiments.benchutil import matmul_gflops, peak_rss_mb, time_interleaved
from placechange_jax.ops.svm import (
    SVMParams,
    svm_objective,
    svm_scores,
    svmlight_c,
    train_svm_bank,
)
from placechange_jax.runtime import shard
from placechange_jax.runtime.spread import default_slices, slice_args, thread_place_slices


def _svm_slice(x, y, mask, c, *, key, **kwargs):
    """One slice of the SVM bank, in its thread."""
    return train_svm_bank(x, y, mask, c, key, **kwargs)


def train_svm_bank_threaded(x, y, mask, c, **kwargs):
    """The SVM bank over one thread per core (``runtime.spread.thread_place_slices``)."""
    fn = functools.partial(_svm_slice, key=jax.random.PRNGKey(0), **kwargs)
    return thread_place_slices(fn, slice_args(x, y, mask, c), x.shape[0])


def _svm_share(x, y, mask, c, key, **kwargs):
    """One device's share of the SVM bank (inside ``shard_map``)."""
    return train_svm_bank(x, y, mask, c, key, **kwargs)


def train_svm_bank_sharded(x, y, mask, c, **kwargs):
    """The SVM bank with its places sharded over every device (``runtime.shard.shard_places``)."""
    static = tuple(sorted(kwargs.items()))
    args = slice_args(x, y, mask, c)
    key = jax.random.PRNGKey(0)
    return shard.shard_places(_svm_share, args, x.shape[0], shared=(key,), static=static)


SEP = 0.15  # class separation: smaller = more overlap


@functools.partial(jax.jit, static_argnums=(1, 2, 3))
def make_places(key: jax.Array, p: int, n: int, d: int) -> tuple[jax.Array, jax.Array]:
    """SIFT-like two-class places: x (P, N, D) float32 unit vectors >= 0, y (P, N) in {-1, +1}.

    Generated one place at a time (``lax.map``) so only the output buffer is large.
    """

    def one(k):
        k1, k2, k3, k4 = jax.random.split(k, 4)
        base = jnp.abs(jax.random.normal(k1, (1, d)))
        delta = SEP * jax.random.normal(k2, (1, d))
        y = jnp.where(jax.random.uniform(k3, (n,)) < 0.5, 1.0, -1.0)
        x = jnp.maximum(base + 0.5 * y[:, None] * delta + jax.random.normal(k4, (n, d)), 0.0)
        return x / jnp.maximum(jnp.linalg.norm(x, axis=-1, keepdims=True), 1e-12), y

    return jax.lax.map(one, jax.random.split(key, p))


def _solver_defaults() -> str:
    """The dcd speed settings ours runs with, read from ``train_svm_bank``'s signature."""
    params = inspect.signature(train_svm_bank).parameters
    names = ("dcd_block", "full_epochs", "working_set", "ws_epochs", "gap_tol")
    return ", ".join(f"{k}={params[k].default}" for k in names)


def _peer_fit(xn: np.ndarray, yn: np.ndarray, c: float) -> tuple[np.ndarray, np.ndarray]:
    """The peer: one scikit-learn LinearSVC per place. Returns w (P, D), b (P,)."""
    from sklearn.svm import LinearSVC

    w = np.zeros(xn.shape[::2], np.float32)
    b = np.zeros(xn.shape[0], np.float32)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # liblinear's ConvergenceWarning at max_iter
        for i in range(xn.shape[0]):
            clf = LinearSVC(loss="hinge", dual=True, C=c).fit(xn[i], yn[i])
            w[i], b[i] = clf.coef_[0], clf.intercept_[0]
    return w, b


def _case(name: str, p: int, n: int, d: int, *, repeats: int) -> dict:
    x, y = make_places(jax.random.PRNGKey(0), p, n, d)
    mask = jnp.ones((p, n), bool)
    c = svmlight_c(x, mask)
    fit = lambda: train_svm_bank_threaded(x, y, mask, c, return_info=True)
    sharded = lambda: train_svm_bank_sharded(x, y, mask, c, return_info=True)
    xn, yn = np.asarray(x), np.asarray(y)  # zero-copy views of the CPU buffers
    cf = float(c)
    times, results = time_interleaved(
        {"ours": fit, "sharded": sharded, "peer": lambda: _peer_fit(xn, yn, cf)},
        repeats=repeats,
        warmups={"peer": lambda: _peer_fit(xn[:1], yn[:1], cf)},  # imports, one place
    )
    ours_s, peer_s = float(np.median(times["ours"])), float(np.median(times["peer"]))
    sharded_s = float(np.median(times["sharded"]))
    per_round = np.asarray(times["peer"]) / np.asarray(times["ours"])
    per_round_s = np.asarray(times["peer"]) / np.asarray(times["sharded"])
    params, info = results["ours"]
    s_params = results["sharded"][0]
    same_w = float(np.max(np.abs(np.asarray(params.w) - np.asarray(s_params.w))))
    ours_obj = np.asarray(svm_objective(params, x, y, mask, c))
    peer = SVMParams(*map(jnp.asarray, results["peer"]))
    peer_obj = np.asarray(svm_objective(peer, x, y, mask, c))

    ratio = ours_obj / peer_obj
    same = np.mean(
        np.sign(np.asarray(svm_scores(params, x))) == np.sign(np.asarray(svm_scores(peer, x))),
        axis=1,
    )
    flops = 4.0 * p * n * (d + 1)  # one dual-CD pass: a dot and an axpy per point and place
    floor_s = flops / (matmul_gflops() * 1e9)
    epochs = np.asarray(info.epochs)
    return {
        "case": name,
        "ours_s": ours_s,
        "peer": "sklearn LinearSVC(hinge, dual, tol=1e-4) loop",
        "peer_s": peer_s,
        "speedup": peer_s / ours_s,
        "agree": bool(np.all(ratio <= 1.01)),  # the target; sign agreement in notes
        "max_rel_err": float(np.max(np.abs(ratio - 1.0))),
        "floor_s": floor_s,
        "sharded_s": sharded_s,  # the bank sharded over the devices, timed in the same rounds
        "sharded_speedup": peer_s / sharded_s,
        "notes": (
            f"P={p} N={n} D={d} C={cf:.3g} solver defaults ({_solver_defaults()}), "
            f"places in {default_slices(p)} slices from threads of this process (sharded over "
            f"{jax.device_count()} CPU devices beside it: {sharded_s:.3f} s, "
            f"{peer_s / sharded_s:.2f}x, per round median {np.median(per_round_s):.2f}; "
            f"max |w_sharded - w_threads| {same_w:.1e}); "
            f"ours and peer timed in the same process on the same data and C; objective ours/peer "
            f"max {ratio.max():.4f} mean {ratio.mean():.4f}; sign agreement min {same.min():.4f}; "
            f"dcd epochs median {np.median(epochs):.0f} max {epochs.max()}; "
            f"floor = one dual-CD pass (4PN(D+1) flops); {repeats} rounds, ours and peer interleaved "
            f"(order alternating), speedup per round median {np.median(per_round):.2f} "
            f"(min {per_round.min():.2f}, max {per_round.max():.2f}); "
            f"peak RSS so far {peak_rss_mb():.0f} MiB in this process"
        ),
    }


def case_svm_256(quick: bool = False, repeats: int = 5) -> dict:
    """256 places x 2,048 points x 128 (quick: 32 x 512 x 128)."""
    if quick:
        return _case("svm_bank_32x512x128", 32, 512, 128, repeats=repeats)
    return _case("svm_bank_256x2048x128", 256, 2048, 128, repeats=repeats)


def case_svm_1731(quick: bool = False, repeats: int = 5) -> dict:
    """1,731 places x 1,000 points x 128, in 16-place blocks (quick: 173 x 200 x 128)."""
    if quick:
        return _case("svm_bank_173x200x128", 173, 200, 128, repeats=repeats)
    return _case("svm_bank_1731x1000x128", 1731, 1000, 128, repeats=repeats)


def main() -> None:
    shard.one_cpu_device_per_core()  # before JAX starts: the sharded bank gets a device per core
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small sizes (seconds)")
    ap.add_argument("--only", choices=["256", "1731"], default=None)
    args = ap.parse_args()
    cases = {"256": case_svm_256, "1731": case_svm_1731}
    rows = [f(args.quick) for k, f in cases.items() if args.only in (None, k)]
    for r in rows:
        print(json.dumps(r))


if __name__ == "__main__":
    main()
