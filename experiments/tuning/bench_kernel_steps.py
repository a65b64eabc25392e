"""Run: ``python -m experiments.tuning.bench_kernel_steps [kcenter] [tile] [shapes] [--places 4]``.

Where the place memory's two kernels spend their time (issue 31), the figures
``docs/benchmarks.md`` quotes beside the coreset and the k-NN, about 2 minutes warm:

* ``kcenter``: ten-frame places of the default city (their SIFT rows scaled and projected to 32
  dims as ``anomaly.coreset`` does; 10 % kept). Per place, the whole greedy loop
  (``ops.kcenter``), the same number of its matrix-vector products with a running min only,
  and the loop with the rows stored transposed (32 × N: other sums, so the rows chosen are
  compared and the first step that differs printed). Then the share of rows that a block
  pruning by the triangle inequality would still have to visit (NumPy, the blocks the rows
  nearest each of the first 64 centres): the bound for pruning exact steps.
* ``tile``: the k-NN's step, a (1,024 × 128) @ (128 × 1,024) product with its running min over
  the rows, and the same tile the other way round (rows × features, min over the rows axis),
  beside the 2,048³ matmul rate the floors are measured with.
* ``shapes`` (not run by default, ~5 minutes): the whole k-NN kernel on 30 queries of
  ``bench_ops``' memory case (10 places × 14,000 rows, 3,000 features) with other tile shapes
  (``--shapes``: feature block × tail × row chunk), rounds interleaved, each round's matmul
  floor beside it, and whether each shape gives the default's bits.

Prints the load average; the timings are medians of interleaved repeats (the CPU is shared).
"""

from __future__ import annotations

import argparse
import os

import numpy as np

from experiments.benchutil import matmul_gflops, time_interleaved, time_median

CORESET, BLOCKS = 0.1, 64


def _places(n_places: int) -> list[np.ndarray]:
    """``n_places`` ten-frame places spread over the default city, as ``_coresets`` sees them."""
    from experiments.bench_scale import _source
    from placechange_jax.predictors.memory import projection
    from placechange_jax.predictors.scaling import scale_descriptors

    _, seq, sift, _, _ = _source(None)
    off, proj = np.asarray(sift.offsets), projection(128)
    starts = np.linspace(0, len(seq) - 10, n_places).astype(int)
    rows = [np.asarray(sift.descriptors[off[s] : off[s + 10]]) for s in starts]
    return [(scale_descriptors(r, "l2") @ proj).astype(np.float32) for r in rows]


def _transposed_kcenter(xt, n_select: int):
    """Greedy k-centre over rows stored (D, N); the same rule as ``ops.kcenter`` without its
    copy handling (the default city's projected rows hold no exact copies)."""
    import jax
    import jax.numpy as jnp

    n = xt.shape[1]
    nx = (xt * xt).sum(0)

    def add(c, mind):
        d = nx + nx[c] - 2.0 * (xt[:, c] @ xt)  # (D,) @ (D, N)
        return jnp.minimum(mind, jnp.maximum(d, 0.0)).at[c].set(-jnp.inf)

    def body(i, carry):
        mind, idx = carry
        w = jnp.argmax(mind).astype(jnp.int32)
        return add(w, mind), idx.at[i].set(w)

    idx0 = jnp.zeros((n_select,), jnp.int32)
    return jax.lax.fori_loop(1, n_select, body, (add(0, jnp.full((n,), jnp.inf)), idx0))[1]


def _products_only(x, n_select: int):
    """``n_select`` of the loop's (N, D) @ (D,) products, each folded into a running min."""
    import jax
    import jax.numpy as jnp

    def body(i, mind):
        return jnp.minimum(mind, x @ x[i])

    return jax.lax.fori_loop(0, n_select, body, jnp.full((x.shape[0],), jnp.inf))


def _pruning_share(x: np.ndarray, n_select: int) -> float:
    """The mean share, over the steps after the first ``BLOCKS`` centres, of rows in blocks whose
    triangle-inequality bound (anchor distance − radius)² lies below the block's largest
    distance to its nearest centre: the rows an exact pruned step must still read."""
    nx = (x * x).sum(1)
    dist = lambda c: np.maximum(nx + nx[c] - 2.0 * (x @ x[c]), 0.0)  # noqa: E731
    mind, centres, shares = dist(0), [0], []
    block = radius = sizes = anchors = None
    for i in range(1, n_select):
        w = int(np.argmax(mind))
        if i == BLOCKS:  # the blocks: the rows nearest each of the first BLOCKS centres
            anchors = np.array(centres)
            d = np.maximum(nx[:, None] + nx[anchors][None] - 2.0 * (x @ x[anchors].T), 0.0)
            block = d.argmin(1)
            radius = np.sqrt(np.array([d[block == b, b].max(initial=0.0) for b in range(BLOCKS)]))
            sizes = np.bincount(block, minlength=BLOCKS)
        if block is not None:
            bound = np.maximum(np.sqrt(dist(w)[anchors]) - radius, 0.0) ** 2
            worst = np.full(BLOCKS, -np.inf)
            np.maximum.at(worst, block, mind)
            shares.append(sizes[bound < worst].sum() / len(x))
        centres.append(w)
        mind = np.minimum(mind, dist(w))
    return float(np.mean(shares))


def _one_place(x: np.ndarray, repeats: int) -> str:
    """One printed row: the three loops on place ``x``, interleaved, and the pruning share."""
    import jax
    import jax.numpy as jnp

    from placechange_jax.ops import kcenter
    from placechange_jax.predictors.memory import coreset_size

    n_select = coreset_size(len(x), CORESET)
    xj, mask = jnp.asarray(x), jnp.ones(len(x), bool)
    xt = jnp.asarray(np.ascontiguousarray(x.T))
    products = jax.jit(_products_only, static_argnames="n_select")
    transposed = jax.jit(_transposed_kcenter, static_argnames="n_select")
    times, out = time_interleaved({
        "whole": lambda: kcenter(xj, mask, n_select=n_select),
        "products": lambda: products(xj, n_select=n_select),
        "transposed": lambda: transposed(xt, n_select=n_select),
    }, repeats=repeats)  # fmt: skip
    differ = np.flatnonzero(np.asarray(out["whole"]) != np.asarray(out["transposed"]))
    same = "yes" if not len(differ) else f"to {differ[0]}"
    ms = {k: 1e3 * float(np.median(v)) for k, v in times.items()}
    return (f"{len(x):10d} {n_select:7d} {ms['whole']:8.1f} {ms['products']:8.1f} "
            f"{ms['transposed']:10.1f} {same:>9s} {_pruning_share(x, n_select):14.1%}")  # fmt: skip


def kcenter_steps(n_places: int, repeats: int) -> None:
    print(f"{'place rows':>10s} {'centres':>7s} {'whole ms':>8s} {'products':>8s} "
          f"{'transposed':>10s} {'same rows':>9s} {'pruning leaves':>14s}")  # fmt: skip
    for x in _places(n_places):
        print(_one_place(x, repeats), flush=True)


def _tile(q2, m, nm, rows_first: bool):
    """15 chunks of the k-NN's step: ``|m|² − 2 q·m`` and the running min over the rows."""
    import jax
    import jax.numpy as jnp

    def body(c, best):
        mc = jnp.roll(m, c, axis=0)  # another chunk of rows each step, the same shape
        if rows_first:
            return jnp.minimum(best, (nm[:, None] + mc @ q2.T).min(0))  # (rows, features)
        return jnp.minimum(best, (nm[None, :] + q2 @ mc.T).min(1))  # (features, rows)

    return jax.lax.fori_loop(0, 15, body, jnp.full((q2.shape[0],), jnp.inf))


def tile_steps(repeats: int) -> None:
    import jax
    import jax.numpy as jnp

    rng = np.random.default_rng(0)
    q2 = jnp.asarray(-2.0 * rng.random((1024, 128), np.float32))
    m = jnp.asarray(rng.random((1024, 128), np.float32))
    nm = (m * m).sum(1)
    fns = {w: jax.jit(lambda q, m, n, w=w: _tile(q, m, n, w == "rows first"))
           for w in ("features first", "rows first")}  # fmt: skip
    rate = matmul_gflops()
    times, out = time_interleaved({w: lambda f=f: f(q2, m, nm) for w, f in fns.items()},
                                  repeats=repeats)  # fmt: skip
    flops = 15 * 2 * 1024 * 1024 * 128
    same = np.array_equal(np.asarray(out["features first"]), np.asarray(out["rows first"]))
    print(f"2,048³ matmul: {rate:.1f} GFLOP/s; the two tiles give the same bits: {same}")
    for w, t in times.items():
        s = float(np.median(t))
        print(f"{w:>15s}: {1e3 * s:7.2f} ms, {flops / s / 1e9:6.1f} GFLOP/s "
              f"({flops / s / 1e9 / rate:.2f}× the square matmul)")  # fmt: skip


SHAPES = "1024x256x1024,1024x256x512,256x128x2048,512x128x2048"


def shape_steps(shapes: str, rounds: int) -> None:
    import jax
    import jax.numpy as jnp

    import placechange_jax.ops.memory as M

    rng = np.random.default_rng(0)
    places, m, n_q, f, f_pad = 10, 14_000, 30, 3_000, 3_072
    memory = rng.random((places * m, 128), dtype=np.float32)
    q = rng.random((n_q, f_pad, 128), dtype=np.float32)
    q_mask = np.arange(f_pad)[None].repeat(n_q, 0) < f
    rows = (np.arange(m)[None] + (np.arange(n_q)[:, None] % places) * m).astype(np.int32)
    args = tuple(map(jnp.asarray, (q, q_mask, memory, rows, np.ones(rows.shape, bool))))
    default = (M._F_BLOCK, M._F_TAIL)
    fns, bits = {}, {}
    for shape in shapes.split(","):
        block, tail, chunk = map(int, shape.split("x"))
        M._F_BLOCK, M._F_TAIL = block, tail  # read when the kernel is traced, just below
        fns[shape] = jax.jit(lambda *a, c=chunk: M._knn_distances(*a, m_chunk=c))
        bits[shape] = np.asarray(fns[shape](*args))
    M._F_BLOCK, M._F_TAIL = default
    first = next(iter(bits.values()))
    flops, times = 2.0 * n_q * f * m * 128, {s: [] for s in fns}
    for r in range(rounds):
        floor = flops / (matmul_gflops() * 1e9)
        for shape, fn in fns.items():
            times[shape].append(time_median(lambda fn=fn: fn(*args), repeats=1, warmup=0))
        print(
            f"round {r}: floor {floor:.3f} s, load {os.getloadavg()[0]:.2f}: "
            + ", ".join(f"{s} {t[-1]:.3f} s ({t[-1] / floor:.2f}×)" for s, t in times.items()),
            flush=True,
        )
    for shape, t in times.items():
        same = np.array_equal(bits[shape], first)
        print(f"{shape:>14s}: median {np.median(t):.3f} s, the first shape's bits: {same}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", nargs="*", default=["kcenter", "tile"], help="kcenter and/or tile")
    ap.add_argument("--places", type=int, default=4, help="places the k-centre part times")
    ap.add_argument("--repeats", type=int, default=5, help="repeats; rounds for shapes")
    ap.add_argument(
        "--shapes", default=SHAPES, help="feature block x tail x row chunk, comma-separated"
    )
    args = ap.parse_args()
    what = set(args.what)
    if what - {"kcenter", "tile", "shapes"}:
        ap.error(f"unknown part(s) {sorted(what - {'kcenter', 'tile', 'shapes'})}: "
                 "expected kcenter, tile, shapes")  # fmt: skip
    print(f"load average {os.getloadavg()[0]:.2f}")
    if "kcenter" in what:
        kcenter_steps(args.places, args.repeats)
    if "tile" in what:
        tile_steps(args.repeats)
    if "shapes" in what:
        shape_steps(args.shapes, args.repeats)
    print(f"load average {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
