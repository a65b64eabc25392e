"""Run: ``python -m experiments.tuning.bench_absence [--repeats 3] [-- OVERRIDES]``.

Where the head's absence (``ranking/absent.py``) spends its time on the default city (issue 30's
cost): the whole ``absence`` call over the query batch (reading the rows' neighbour distances the
bank stores, and measuring them as for an older bank), then, on its first chunk of 16 queries,
its three parts — each reference row's distance to the query, its distance to the place's other
frames, the spread over the query's features — each beside its earlier form: the two distances
as the memory's k-NN kernel (which skips each query's padding; the module's) and as the dense
product over the batch's padded shape (before), the spread as the matmul expansion on centred
keypoints (the module's) and by a broadcast (F, R, 2) difference (before), with the largest
differences. Medians of ``--repeats`` warm calls, the float32 matmul rate and the load average
beside them. About 1-2 min warm.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np


def _median_s(fn, repeats: int) -> float:
    import jax

    jax.block_until_ready(fn())  # compiled
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def _dense_nearest(a, a_mask, b, b_mask):
    """The distances as first written: the full padded (R, M) product, masked, its minimum."""
    import jax.numpy as jnp

    d = (a * a).sum(1)[:, None] + (b * b).sum(1)[None] - 2.0 * a @ b.T
    d = jnp.where(b_mask[None], d, jnp.inf).min(1)
    return jnp.where(a_mask & jnp.isfinite(d), jnp.sqrt(jnp.maximum(d, 0.0)), jnp.nan)


def _broadcast_spread(e, p, q, sigma):
    """The spread as first written: the (F, R, 2) differences, squared and summed."""
    import jax.numpy as jnp

    ok = jnp.isfinite(e) & jnp.isfinite(p).all(1)
    e0, p0 = jnp.where(ok, e, 0.0), jnp.where(ok[:, None], p, 0.0)
    prior = jnp.nanmedian(jnp.where(ok, e, jnp.nan))
    d2 = ((q[:, None, :] - p0[None]) ** 2).sum(-1)
    w = jnp.where(ok[None], jnp.exp(-d2 / (2.0 * sigma * sigma)), 0.0)
    return ((w * e0[None]).sum(1) + prior) / (w.sum(1) + 1.0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    argv = sys.argv[1:]
    cut = argv.index("--") if "--" in argv else len(argv)
    args, overrides = ap.parse_args(argv[:cut]), argv[cut + 1 :]

    import jax
    import jax.numpy as jnp

    from experiments.benchutil import matmul_gflops
    from placechange_jax import pipeline as P
    from placechange_jax.config import compose_config
    from placechange_jax.evaluation import query_batch
    from placechange_jax.ops.memory import knn_distances
    from placechange_jax.predictors.scaling import scale_descriptors
    from placechange_jax.ranking import Head
    from placechange_jax.ranking import absent as A
    from placechange_jax.ranking.select import reference_places

    cfg = compose_config(["experiment.figures=false", *overrides])
    inputs, feats, places, banks = P.train_stages(cfg)
    place = reference_places(inputs.queries.refs, places.of_frame, places.table.n_places,
                             cfg.selection.name, cfg.selection.seed)  # fmt: skip
    b = query_batch(inputs.seq, feats.sift, inputs.queries, np.asarray(place),
                    cfg.classifier.scaling)  # fmt: skip
    head, mem, scaling = Head.of_config(cfg.head), banks.memory, cfg.classifier.scaling
    load0, gflops = os.getloadavg()[0], matmul_gflops()
    whole = {}
    for label, m in [("the bank's stored distances", mem),
                     ("measuring them", mem._replace(near=None, near_frames=0))]:  # fmt: skip
        whole[label] = _median_s(lambda m=m: A.absence(
            m, b.x, b.mask, b.xy, b.place, b.refs, scaling=scaling, sigma=head.absent_sigma,
            gate=head.absent_gate).z, args.repeats)  # fmt: skip
    # the first chunk, padded as absence pads it (the batch's largest frame and neighbourhood)
    rows = [A._rows(mem, int(p), int(r)) for p, r in zip(b.place, b.refs, strict=True)]
    n_ref = A._round_up(max(len(r) for r, _ in rows))
    n_own = A._round_up(max(len(o) for _, o in rows))
    used = np.unique(np.concatenate([i for pair in rows[: A._CHUNK] for i in pair]))
    table = jnp.asarray(scale_descriptors(mem.rows[used], scaling))
    ri, rm = A._indexed([r for r, _ in rows[: A._CHUNK]], used, n_ref)
    oi, om = A._indexed([o for _, o in rows[: A._CHUNK]], used, n_own)
    ri, rm, oi, om = map(jnp.asarray, (ri, rm, oi, om))
    xr = jnp.where(rm[..., None], table[ri], 0.0)
    xo = jnp.where(om[..., None], table[oi], 0.0)
    pr = jnp.where(rm[..., None], jnp.asarray(mem.keypoints[:, :2])[used[ri]], 0.0)
    kp = np.nan_to_num(np.asarray(b.xy, np.float32)[..., :2])
    xq, mq, kq = (jnp.asarray(A._chunk(np.asarray(a), 0, A._CHUNK)) for a in (b.x, b.mask, kp))
    c, f, d = xq.shape
    flat, features = xq.reshape(c * f, d), jnp.arange(c * f, dtype=jnp.int32).reshape(c, f)
    each = lambda f: jax.jit(lambda *t: jax.lax.map(lambda r: f(*r), t))  # noqa: E731
    dense = each(_dense_nearest)
    e = jnp.where(rm, knn_distances(xr, rm, flat, features, mq)
                  - knn_distances(xr, rm, table, oi, om), jnp.nan)  # fmt: skip
    sigma = float(head.absent_sigma)
    new = each(lambda e, p, q: A.spread(e, p, q, sigma))
    old = each(lambda e, p, q: _broadcast_spread(e, p, q, sigma))
    parts = {
        "reference rows to the query (k-NN kernel, the module's)":
            lambda: knn_distances(xr, rm, flat, features, mq),
        "reference rows to the query (dense padded, before)": lambda: dense(xr, rm, xq, mq),
        "reference rows to the other frames (k-NN kernel)":
            lambda: knn_distances(xr, rm, table, oi, om),
        "reference rows to the other frames (dense padded)": lambda: dense(xr, rm, xo, om),
        "the spread (matmul expansion, the module's)": lambda: new(e, pr, kq),
        "the spread (broadcast differences, before)": lambda: old(e, pr, kq),
    }  # fmt: skip
    print(f"load {load0:.1f} -> {os.getloadavg()[0]:.1f}, matmul {gflops:.1f} GFLOP/s; "
          f"{len(rows)} queries, F {b.x.shape[1]}, reference rows padded to {n_ref}, "
          f"the other frames' rows to {n_own}; the valid (reference, other) pairs "
          f"{sum(len(r) * len(o) for r, o in rows) / (len(rows) * n_ref * n_own):.0%} "
          "of the padded ones")  # fmt: skip
    for label, sec in whole.items():
        print(f"  absence, the whole batch, {label:28s} {sec:7.3f} s")
    for name, fn in parts.items():
        print(f"  first {A._CHUNK} queries: {name:58s} {_median_s(fn, args.repeats):7.3f} s")
    e_dense = dense(xr, rm, xq, mq) - dense(xr, rm, xo, om)
    print(f"  the absences' largest difference, kernel vs dense: "
          f"{float(jnp.nanmax(jnp.abs(e - e_dense))):.2e}")  # fmt: skip
    diff = float(jnp.nanmax(jnp.abs(new(e, pr, kq) - old(e, pr, kq))))
    print(f"  the two spreads' largest difference: {diff:.2e}")


if __name__ == "__main__":
    main()
