"""Run: ``python -m experiments.tuning.bench_kcenter_exact [--places 4] [--repeats 5]``.

Exact-integer rows for the k-centre coreset (issue 31's 60 s), the figures ``docs/benchmarks.md``
quotes beside the coreset: the places of ``bench_kernel_steps kcenter`` (the default city's
rows scaled and projected as ``anomaly.coreset`` does, 10 % kept), each projected row rounded
to integers of at most 362 in magnitude, so that every term of the distance expansion is an
exact float32 integer and any summation order gives the same distances. Per place, three loops
that must then choose the same rows, interleaved: ``ops.kcenter`` itself; candidate batches (the
next centres searched among the ``B`` rows farthest from the chosen ones, one (N × 32) @ (32 × B)
product per batch, the batch left when its best candidate is no longer the arg-max); and the
product as 32 fused multiply-adds over rows stored 32 × N. Then the loop's products alone with
the rows stored as float32, bfloat16, float16, int16 and int8 (the same integers), and the share
of the rows chosen from the rounded rows that the float rows' selection also chose. About
2 minutes warm; prints the load average.
"""

from __future__ import annotations

import argparse
import os

import numpy as np

from experiments.benchutil import time_interleaved
from experiments.tuning.bench_kernel_steps import CORESET, _places

LIMIT = 362  # 32 · (2 · 362)² < 2**24: every distance of the expansion is an exact integer


def _candidates(x, n_select: int, block: int):
    """Greedy k-centre (``ops.kcenter``'s rule, all rows valid and distinct) by candidate
    batches: (indices, batches)."""
    import jax
    import jax.numpy as jnp

    from placechange_jax.ops.matching import _first_extreme

    nx = (x * x).sum(1)

    def batch(carry):
        i, mind, idx, nb = carry
        _, cand = jax.lax.top_k(mind, block)  # the next winner is cand[0]
        d = jnp.maximum(nx[None] + nx[cand][:, None] - 2.0 * (x[cand] @ x.T), 0.0)  # (B, N)

        def winner(mind):
            _, w = _first_extreme(mind, 0, "max")
            hit = cand == w
            return w.astype(jnp.int32), hit.any(), jnp.argmax(hit)

        def step(c):
            i, mind, idx, w, _, p = c
            mind = jnp.minimum(mind, d[p]).at[w].set(-jnp.inf)
            return (i + 1, mind, idx.at[i].set(w), *winner(mind))

        init = (i, mind, idx, *winner(mind))
        i, mind, idx, *_ = jax.lax.while_loop(lambda c: c[4] & (c[0] < n_select), step, init)
        return i, mind, idx, nb + 1

    init = (jnp.int32(0), jnp.full(x.shape[:1], jnp.inf), jnp.zeros(n_select, jnp.int32), 0)
    _, _, idx, nb = jax.lax.while_loop(lambda c: c[0] < n_select, batch, init)
    return idx, nb


def _fused(x, n_select: int):
    """Greedy k-centre with the product as 32 fused multiply-adds over rows stored (32, N)."""
    import jax
    import jax.numpy as jnp

    from placechange_jax.ops.matching import _first_extreme

    xt = x.T
    nx = (xt * xt).sum(0)

    def add(c, mind):
        col = xt[:, c]
        dot = sum(xt[k] * col[k] for k in range(xt.shape[0]))
        return jnp.minimum(mind, jnp.maximum(nx + nx[c] - 2.0 * dot, 0.0)).at[c].set(-jnp.inf)

    def body(i, carry):
        mind, idx = carry
        _, w = _first_extreme(mind, 0, "max")
        return add(w, mind), idx.at[i].set(w.astype(jnp.int32))

    idx0 = jnp.zeros(n_select, jnp.int32)
    return jax.lax.fori_loop(1, n_select, body, (add(0, jnp.full(x.shape[:1], jnp.inf)), idx0))[1]


def _products(x, n_select: int):
    """``n_select`` of the loop's products in the rows' own dtype (float32 or int32
    accumulation), each folded into a running min."""
    import jax
    import jax.numpy as jnp

    acc = jnp.int32 if jnp.issubdtype(x.dtype, jnp.integer) else jnp.float32

    def body(i, mind):
        return jnp.minimum(mind, jnp.dot(x, x[i], preferred_element_type=acc).astype(jnp.float32))

    return jax.lax.fori_loop(0, n_select, body, jnp.full(x.shape[:1], jnp.inf))


def _one_place(x: np.ndarray, repeats: int) -> str:
    import jax
    import jax.numpy as jnp

    from placechange_jax.ops import kcenter
    from placechange_jax.predictors.memory import coreset_size

    n_select = coreset_size(len(x), CORESET)
    q = np.round(x * (LIMIT / np.abs(x).max())).astype(np.float32)
    qj, mask = jnp.asarray(q), jnp.ones(len(x), bool)
    cand = jax.jit(_candidates, static_argnames=("n_select", "block"))
    fused = jax.jit(_fused, static_argnames="n_select")
    products = jax.jit(_products, static_argnames="n_select")
    small = np.round(x * (127 / np.abs(x).max()))  # fits int8
    dtypes = {"f32": jnp.float32, "bf16": jnp.bfloat16, "f16": jnp.float16, "i16": jnp.int16,
              "i8": jnp.int8}  # fmt: skip
    loops = {"kcenter": lambda: kcenter(qj, mask, n_select=n_select),
             "candidates": lambda: cand(qj, n_select=n_select, block=32)[0],
             "fused": lambda: fused(qj, n_select=n_select)}  # fmt: skip
    rows = {k: jnp.asarray(small, d) for k, d in dtypes.items()}
    loops |= {k: (lambda k=k: products(rows[k], n_select=n_select)) for k in dtypes}
    times, out = time_interleaved(loops, repeats=repeats)
    ref = np.asarray(out["kcenter"])
    same = all(np.array_equal(np.asarray(out[k]), ref) for k in ("candidates", "fused"))
    batches = int(cand(qj, n_select=n_select, block=32)[1])
    floats = np.asarray(kcenter(jnp.asarray(x), mask, n_select=n_select))
    overlap = len(np.intersect1d(ref, floats)) / n_select
    ms = {k: 1e3 * float(np.median(v)) for k, v in times.items()}
    return (f"{len(x):7d} {n_select:6d} {ms['kcenter']:8.1f} {ms['candidates']:10.1f} "
            f"{n_select / batches:6.1f} {ms['fused']:7.1f} {str(same):>5s} {overlap:8.1%}  "
            + " ".join(f"{ms[k]:6.1f}" for k in dtypes))  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--places", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    print(f"load average {os.getloadavg()[0]:.2f}")
    print(f"{'rows':>7s} {'centres':>6s} {'kcenter':>8s} {'candidates':>10s} {'steps/b':>6s} "
          f"{'fused':>7s} {'same':>5s} {'overlap':>8s}  products ms: f32 bf16 f16 i16 i8")  # fmt: skip
    for x in _places(args.places):
        print(_one_place(x, args.repeats), flush=True)
    print(f"load average {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
