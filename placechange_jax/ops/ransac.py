"""Batched robust two-view model fits: RANSAC for many image pairs at once (issue 30 §2).

:func:`ransac` fits a homography or a fundamental matrix to each of ``P`` pairs of matched
keypoints, padded to a common ``M`` with a mask. Every pair draws the same fixed number of
hypotheses from its own key (``fold_in(key, pair)``); the hypotheses are solved and scored as
arrays, a ``lax.scan`` over chunks of them keeps each pair's best, and a few least-squares refits
on the best model's inliers (the LO step) follow. No host loop, no early stop. Float32
throughout; the same key gives the same result, and padding (more matches masked out or more
pairs) does not change a pair's draws.

:func:`ransac`'s docstring states the rules (normalisation, solvers, errors, choice, ok); each
solver's own docstring its algebra (:func:`_homography4`, :func:`_null_vector`, :func:`_rank2`).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..errors import ConfigError
from ..names import GEOMETRY

__all__ = ["MODELS", "RansacResult", "matched_points", "ransac", "transfer_errors"]

MODELS = tuple(g for g in GEOMETRY if g != "none")  # "homography", "fundamental"
SAMPLE_SIZE = {"homography": 4, "fundamental": 8}
_F32 = jnp.float32


class RansacResult(NamedTuple):
    """Per pair: the model (pixels), its inliers, their count and whether the fit is usable."""

    model: jax.Array  # (P, 3, 3): dst ~ H src (H[2, 2] = 1), or dstᵀ F src = 0 (|F| = 1)
    inliers: jax.Array  # (P, M) bool
    count: jax.Array  # (P,) int32
    ok: jax.Array  # (P,) bool


# ----------------------------------------------------------------------------- 3×3 algebra
# Stacks of small matrices are (*batch, 3, 3). On XLA:CPU a batched ``matmul`` and reductions
# over the minor axis vectorise; reductions over a major axis do not (measured: 10-60× slower).


def _cross(a: jax.Array, b: jax.Array) -> jax.Array:
    """Cross product of (..., 3) vectors."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return jnp.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], -1)


def _adj(a: jax.Array) -> jax.Array:
    """Adjugate of (..., 3, 3): ``a @ adj(a) = det(a) I``; its columns cross a's rows."""
    r0, r1, r2 = a[..., 0, :], a[..., 1, :], a[..., 2, :]
    return jnp.stack([_cross(r1, r2), _cross(r2, r0), _cross(r0, r1)], -1)


def _unit(x: jax.Array, axes) -> jax.Array:
    return x / jnp.sqrt((x * x).sum(axes, keepdims=True))


def _rank2(f: jax.Array, iters: int = 4) -> jax.Array:
    """The nearest rank-2 matrix (Frobenius) of each (..., 3, 3): ``f (I − v vᵀ)``.

    ``v`` is the right singular vector of the smallest singular value: the dominant right
    singular vector of the cofactor matrix ``C = adj(f)ᵀ`` (singular values σ₂σ₃, σ₁σ₃, σ₁σ₂),
    found by power iteration on ``CᵀC`` from ``C``'s longest row; each step shrinks the error by
    ``(σ₃/σ₂)²``.
    """
    c = jnp.swapaxes(_adj(f), -1, -2)  # rows: the crosses of f's rows, all ∝ v when rank(f) = 2
    n = (c * c).sum(-1)  # (..., 3)
    first = jnp.argmax(n, -1)[..., None, None]
    v = jnp.take_along_axis(c, first, axis=-2)[..., 0, :]  # (..., 3) C's longest row
    ctc = jnp.swapaxes(c, -1, -2) @ c
    for _ in range(iters):
        v = (ctc @ _unit(v, -1)[..., None])[..., 0]
    v = _unit(v, -1)
    fv = (f @ v[..., None])[..., 0]  # (..., 3) = f v
    return f - fv[..., :, None] * v[..., None, :]


# ----------------------------------------------------------------------------- normalisation


def _normaliser(x: jax.Array, valid: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Hartley normalisation of one pair's side: (centre (2,), scale (), points (M, 2))."""
    w = valid.astype(_F32)
    n = jnp.maximum(w.sum(), 1.0)
    c = (x * w[:, None]).sum(0) / n
    d = jnp.sqrt(((x - c) ** 2).sum(1))
    mean = (d * w).sum() / n
    s = jnp.where(mean > 0, jnp.sqrt(2.0) / jnp.maximum(mean, 1e-30), 1.0)
    return c, s, (x - c) * s


def _denormalise(m, kind: str, cs, ss, cd, sd) -> jax.Array:
    """Normalised model -> pixels: ``Td⁻¹ H Ts`` (H[2, 2] = 1) or ``Tdᵀ F Ts`` (unit norm)."""
    one, zero = jnp.ones((), _F32), jnp.zeros((), _F32)
    ts = jnp.array([[ss, zero, -ss * cs[0]], [zero, ss, -ss * cs[1]], [zero, zero, one]])
    if kind == "homography":
        td_inv = jnp.array([[1 / sd, zero, cd[0]], [zero, 1 / sd, cd[1]], [zero, zero, one]])
        h = td_inv @ m @ ts
        big = jnp.abs(h[2, 2]) > 1e-8 * jnp.sqrt((h * h).sum())
        return jnp.where(big, h / jnp.where(big, h[2, 2], 1.0), _unit(h, (-2, -1)))
    td = jnp.array([[sd, zero, -sd * cd[0]], [zero, sd, -sd * cd[1]], [zero, zero, one]])
    return _unit(td.T @ m @ ts, (-2, -1))


# ----------------------------------------------------------------------------- minimal solvers


def _homography4(xs: jax.Array, xd: jax.Array) -> jax.Array:
    """The homography through 4 correspondences, (..., 4, 2) each -> (..., 3, 3).

    For 4 points ``p₁..p₄`` the matrix ``A = [p₁ p₂ p₃] diag(λ)`` with ``λ = adj([p₁ p₂ p₃]) p₄``
    maps the basis ``e₁, e₂, e₃, (1, 1, 1)`` onto them (up to scale); ``H = B adj(A)`` maps
    the source points onto the destination points. Three collinear points give a rank-deficient
    ``H`` whose errors rule it out.
    """

    def basis(p):
        ph = jnp.concatenate([p, jnp.ones_like(p[..., :1])], -1)  # (..., 4, 3)
        m = jnp.swapaxes(ph[..., :3, :], -1, -2)  # (..., 3, 3): columns p₁ p₂ p₃
        lam = (_adj(m) @ ph[..., 3, :, None])[..., 0]  # (..., 3) = adj(m) p₄
        return m * lam[..., None, :]

    return _unit(basis(xd) @ _adj(basis(xs)), (-2, -1))


def _null_vector(a: jax.Array) -> jax.Array:
    """Unit null vector of each (..., n, n + 1) matrix by Gauss–Jordan with column pivoting.

    Row ``k`` (in order) pivots on its largest entry among the columns not yet used (ties: the
    first), is scaled to a leading 1 and clears that column from every other row: no entry of
    the solution is assumed non-zero (``F[2, 2] ≈ 0`` under forward motion). The one column
    never chosen is free (= 1); each pivot column takes minus its row's free entry.
    """
    n, m = a.shape[-2:]
    cols, rows = jnp.arange(m), jnp.arange(n)
    col_free = jnp.ones(a.shape[:-2] + (m,), bool)
    pivots = []
    for k in range(n):
        r = a[..., k, :]  # (..., m)
        score = jnp.where(col_free, jnp.abs(r), -1.0)
        j = jnp.where(score == score.max(-1, keepdims=True), cols, m).min(-1, keepdims=True)
        is_j = cols == j  # (..., m)
        prow = r / jnp.where(is_j, r, 0.0).sum(-1, keepdims=True)
        colj = jnp.where(is_j[..., None, :], a, 0.0).sum(-1)  # (..., n) the pivot column
        eliminated = a - colj[..., :, None] * prow[..., None, :]
        a = jnp.where((rows == k)[:, None], prow[..., None, :], eliminated)
        col_free = col_free & ~is_j
        pivots.append(j)
    free = jnp.where(col_free[..., None, :], a, 0.0).sum(-1)  # (..., n) the free column
    pivot = jnp.concatenate(pivots, -1)  # (..., n) row k's pivot column
    x = col_free.astype(a.dtype) - jnp.where(
        pivot[..., :, None] == cols, free[..., :, None], 0.0
    ).sum(-2)
    return _unit(x, -1)


def _epipolar_rows(xs: jax.Array, xd: jax.Array) -> jax.Array:
    """8-point rows ``(u x, u y, u, v x, v y, v, x, y, 1)`` of ``x'ᵀ F x = 0``: (..., 9)."""
    x, y, u, v = xs[..., 0], xs[..., 1], xd[..., 0], xd[..., 1]
    return jnp.stack([u * x, u * y, u, v * x, v * y, v, x, y, jnp.ones_like(x)], -1)


def _fundamental8(xs: jax.Array, xd: jax.Array) -> jax.Array:
    """Rank-2 fundamental matrix through 8 correspondences, (..., 8, 2) each -> (..., 3, 3)."""
    f = _null_vector(_epipolar_rows(xs, xd)).reshape(xs.shape[:-2] + (3, 3))
    return _unit(_rank2(f), (-2, -1))


# ----------------------------------------------------------------------------- errors


def _errors(m, xs, xd, kind: str, ss, sd) -> jax.Array:
    """Pixel² errors of models (..., 3, 3) on one pair's normalised matches (M, 2) -> (..., M).

    A normalised distance is the pixel distance times that side's scale, so the forward error
    is divided by ``sd²``, the backward by ``ss²``; Sampson's denominator weighs the two lines'
    normals likewise (``Fₚ = Tdᵀ F Ts`` scales their first two components by ``sd`` / ``ss``).
    """

    def apply(h, p):  # h (..., 3, 3), p (M, 2) -> three (..., M) rows of h [p; 1]
        return [h[..., r, 0, None] * p[:, 0] + h[..., r, 1, None] * p[:, 1] + h[..., r, 2, None]
                for r in range(3)]  # fmt: skip

    if kind == "homography":
        a, b, c = apply(m, xs)
        fwd = ((xd[:, 0] - a / c) ** 2 + (xd[:, 1] - b / c) ** 2) / sd**2
        a, b, c = apply(_adj(m), xd)
        bwd = ((xs[:, 0] - a / c) ** 2 + (xs[:, 1] - b / c) ** 2) / ss**2
        return 0.5 * (fwd + bwd)
    l0, l1, l2 = apply(m, xs)  # epipolar lines in the destination image
    k0, k1, _ = apply(jnp.swapaxes(m, -1, -2), xd)  # ... and in the source image
    r = xd[:, 0] * l0 + xd[:, 1] * l1 + l2
    return r * r / (sd**2 * (l0 * l0 + l1 * l1) + ss**2 * (k0 * k0 + k1 * k1))


def _msac(err, valid, t2) -> jax.Array:
    """MSAC loss ``Σ_valid min(e / t², 1)`` over the last axis; NaN errors count as outliers."""
    return jnp.where(valid & (err <= t2), err / t2, jnp.where(valid, 1.0, 0.0)).sum(-1)


def transfer_errors(model: jax.Array, src: jax.Array, dst: jax.Array, kind: str) -> jax.Array:
    """Pixel² errors of pixel-space models on their matches (the rule :func:`ransac` applies).

    Args:
      model: (P, 3, 3) homographies (``dst ~ H src``) or fundamental matrices.
      src, dst: (P, M, 2) matched keypoints in pixels.
      kind: ``"homography"`` (symmetric transfer error) or ``"fundamental"`` (Sampson error).

    Returns:
      (P, M) float32 squared errors in pixels².
    """
    one = jnp.ones((), _F32)
    return jax.vmap(lambda m, s, d: _errors(m, s, d, kind, one, one))(
        model.astype(_F32), src.astype(_F32), dst.astype(_F32)
    )


def matched_points(kp_a: jax.Array, kp_b: jax.Array, match: jax.Array):
    """:func:`ransac`'s inputs from a matcher's output (e.g. :func:`.matching.mutual_nn_batch`).

    Args:
      kp_a: (P, N, 2) keypoints of each pair's first frame (the model maps from it).
      kp_b: (P, N_b, 2) keypoints of the second frame.
      match: (P, N) int index into ``kp_b`` of each ``kp_a`` row's match, −1 for none.

    Returns:
      ``(src (P, N, 2), dst (P, N, 2), mask (P, N))`` float32, float32, bool.
    """
    match = jnp.asarray(match)
    dst = jnp.take_along_axis(jnp.asarray(kp_b, _F32), jnp.maximum(match, 0)[..., None], axis=1)
    return jnp.asarray(kp_a, _F32), dst, match >= 0


# ----------------------------------------------------------------------------- refit (LO)


def _refit(xs, xd, w, kind: str) -> jax.Array:
    """Least-squares model on weighted matches: the smallest eigenvector of ``AᵀA`` (9 × 9)."""
    if kind == "homography":
        x, y, u, v = xs[:, 0], xs[:, 1], xd[:, 0], xd[:, 1]
        one, zero = jnp.ones_like(x), jnp.zeros_like(x)
        r1 = jnp.stack([zero, zero, zero, -x, -y, -one, v * x, v * y, v], -1)  # (M, 9)
        r2 = jnp.stack([x, y, one, zero, zero, zero, -u * x, -u * y, -u], -1)
        ata = (r1.T * w) @ r1 + (r2.T * w) @ r2  # (9, M) @ (M, 9) -> (9, 9)
    else:
        r = _epipolar_rows(xs, xd)  # (M, 9)
        ata = (r.T * w) @ r
    m = jnp.linalg.eigh(ata)[1][:, 0].reshape(3, 3)
    return _unit(_rank2(m) if kind == "fundamental" else m, (-2, -1))


# ----------------------------------------------------------------------------- one pair


def _floyd(u: jax.Array, n: jax.Array, s: int) -> jax.Array:
    """``s`` distinct indices in ``[0, n)`` per column of ``u`` (s, H) uniforms: Floyd's algorithm.

    Step ``j`` draws ``t`` in ``[0, n − s + j]`` and takes the top value itself if ``t`` is
    already chosen, which leaves every ``s``-subset equally likely.
    """
    chosen: list[jax.Array] = []
    for j in range(s):
        top = n - s + j
        t = jnp.minimum(jnp.floor(u[j] * (top + 1)).astype(jnp.int32), top)
        taken = jnp.zeros(t.shape, bool)
        for c in chosen:
            taken = taken | (t == c)
        chosen.append(jnp.where(taken, top, t))
    picks = jnp.stack(chosen)  # (s, H)
    return jnp.clip(picks, 0, jnp.maximum(n - 1, 0))  # n < s: repeats, and the pair is not ok


def _fit_one(key, src, dst, valid, t2, min_inliers, *, kind, hypotheses, chunk, refine):
    """:func:`ransac` for one pair: src, dst (M, 2), valid (M,) -> (model, inliers, count, ok)."""
    s = SAMPLE_SIZE[kind]
    n = valid.sum()
    cs, ss, xs = _normaliser(src, valid)
    cd, sd, xd = _normaliser(dst, valid)
    order = jnp.argsort(~valid, stable=True)  # valid matches first, in their order
    pick = order[_floyd(jax.random.uniform(key, (s, hypotheses)), n, s).T]  # (H, s)
    solve = _homography4 if kind == "homography" else _fundamental8
    models = solve(xs[pick], xd[pick])  # (H, 3, 3)
    pad = (-hypotheses) % chunk  # repeats of hypothesis 0 never beat it (ties: first)
    models = jnp.concatenate([models, jnp.broadcast_to(models[:1], (pad, 3, 3))])
    models = models.reshape(-1, chunk, 3, 3)

    def best_of(m):  # m (chunk, 3, 3) -> this chunk's lowest loss and its model
        loss = _msac(_errors(m, xs, xd, kind, ss, sd), valid, t2)  # (chunk,)
        i = jnp.argmin(loss)
        return loss[i], m[i]

    def local(_, best):  # LO: refit on the inliers, kept only if the loss drops
        loss, model = best
        inl = valid & (_errors(model, xs, xd, kind, ss, sd) <= t2)
        m2 = _refit(xs, xd, inl.astype(_F32), kind)
        loss2 = _msac(_errors(m2, xs, xd, kind, ss, sd), valid, t2)
        better = loss2 < loss
        return jnp.where(better, loss2, loss), jnp.where(better, m2, model)

    losses, cands = jax.lax.map(best_of, models)  # (C,), (C, 3, 3): one candidate per chunk
    losses, cands = jax.vmap(lambda c: jax.lax.fori_loop(0, refine, local, c))((losses, cands))
    model = cands[jnp.argmin(losses)]  # ties: the first chunk's
    enough = n >= s
    inliers = valid & enough & (_errors(model, xs, xd, kind, ss, sd) <= t2)
    count = inliers.sum().astype(jnp.int32)
    out = _denormalise(model, kind, cs, ss, cd, sd)
    finite = jnp.all(jnp.isfinite(out))
    out = jnp.where(enough & finite, out, jnp.zeros((3, 3), _F32))
    return out, inliers, count, enough & finite & (count >= min_inliers)


def _ransac(key, src, dst, mask, threshold, min_inliers, *, kind, hypotheses, chunk, refine):
    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(src.shape[0]))
    t2 = jnp.asarray(threshold, _F32) ** 2

    def one(k, s, d, v):
        return _fit_one(k, s, d, v, t2, min_inliers, kind=kind, hypotheses=hypotheses,
                        chunk=chunk, refine=refine)  # fmt: skip

    return RansacResult(*jax.vmap(one)(keys, src, dst, mask))


_ransac_jit = jax.jit(_ransac, static_argnames=("kind", "hypotheses", "chunk", "refine"))


def _check_setting(name: str, value, ok: bool, expected: str) -> None:
    if not ok:
        raise ConfigError(f"ransac: {name} must be {expected}, got {value!r}")


def ransac(
    key: jax.Array,
    src: jax.Array,
    dst: jax.Array,
    mask: jax.Array | None = None,
    *,
    model: str = "homography",
    threshold: float = 3.0,
    hypotheses: int = 1000,
    min_inliers: int = 15,
    refine: int = 4,
    chunk: int = 128,
) -> RansacResult:
    """Robust homography / fundamental-matrix fits for ``P`` pairs of matches at once.

    Each pair's valid points are normalised (Hartley: centroid to the origin, mean distance √2)
    before anything is solved; errors are converted back to pixels exactly. Minimal solvers:
    the homography through 4 correspondences in closed form, the 4-point DLT's solution
    without an SVD (:func:`_homography4`); the fundamental matrix as the 8-point null vector by
    Gauss–Jordan with column pivoting, no entry of ``F`` assumed non-zero (:func:`_null_vector`),
    then rank 2 by removing the smallest singular direction (:func:`_rank2`). Errors (pixels²):
    for a homography the symmetric transfer error, the mean of the forward and the backward
    squared reprojection errors (OpenCV USAC's ``SYMM_REPR_ERR``); for a fundamental matrix the
    Sampson error. A match is an inlier when its error ≤ ``threshold²``.

    Choice: each chunk of ``chunk`` hypotheses yields its best by the MSAC loss
    ``Σ min(e / t², 1)`` over the pair's valid matches (ties: the first drawn); each of these
    candidates gets ``refine`` LO steps (a least-squares refit of the normalised DLT / 8-point
    on its inliers, the smallest eigenvector of ``AᵀA``, kept only if it lowers the loss), and
    the lowest loss wins. A noisy minimal sample's model is a poor seed: LO on one seed alone
    left 1 fit in 9 at a wrong fundamental matrix (docs/notes/ransac.md). A pair is ok when it
    has at least the minimal sample (4 / 8 valid matches) and its final model has
    ≥ ``min_inliers`` inliers; otherwise the caller falls back and counts it.

    Args:
      key: a ``jax.random`` key; pair ``p`` draws from ``fold_in(key, p)``.
      src: (P, M, 2) keypoints in the first image of each pair (pixels), padded to ``M``.
      dst: (P, M, 2) their matches in the second image.
      mask: (P, M) bool valid matches (None: all valid).
      model: ``"homography"`` (``dst ~ H src``) or ``"fundamental"`` (``dstᵀ F src = 0``).
      threshold: inlier threshold in pixels on the symmetric transfer / Sampson error (traced).
      hypotheses: minimal samples drawn per pair (static, ≥ 1).
      min_inliers: fewest inliers of an ok fit (traced).
      refine: LO refits on the inliers after the sampling (static, ≥ 0).
      chunk: hypotheses scored per scan step (static; memory ~ P × chunk × M).

    Returns:
      :class:`RansacResult`: ``model`` (P, 3, 3) in pixels (zeros where a pair has fewer than
      the minimal 4 / 8 valid matches), ``inliers`` (P, M), ``count`` (P,), ``ok`` (P,).

    Raises:
      ConfigError: an unknown ``model`` or an out-of-range setting (names it).
      ValueError: mismatched shapes.
    """
    _check_setting("model", model, model in MODELS, f"one of {MODELS}")
    for name, value, low in (("hypotheses", hypotheses, 1), ("refine", refine, 0),
                             ("chunk", chunk, 1)):  # fmt: skip
        ok = isinstance(value, int) and not isinstance(value, bool) and value >= low
        _check_setting(name, value, ok, f"an int >= {low}")
    if isinstance(threshold, int | float):
        _check_setting("threshold", threshold, 0 < threshold < float("inf"), "> 0 and finite")
    src, dst = jnp.asarray(src, _F32), jnp.asarray(dst, _F32)
    if src.ndim != 3 or src.shape[-1] != 2 or dst.shape != src.shape:
        raise ValueError(
            f"ransac: src and dst must both be (P, M, 2), got {src.shape}, {dst.shape}"
        )
    mask = jnp.ones(src.shape[:2], bool) if mask is None else jnp.asarray(mask, bool)
    if mask.shape != src.shape[:2]:
        raise ValueError(f"ransac: mask must have shape {src.shape[:2]}, got {mask.shape}")
    p, m = src.shape[:2]
    if p == 0 or m == 0:  # nothing to sample: every pair is not ok
        z = jnp.zeros((p,), jnp.int32)
        return RansacResult(jnp.zeros((p, 3, 3), _F32), jnp.zeros((p, m), bool), z, z > 0)
    return _ransac_jit(key, src, dst, mask, threshold, min_inliers, kind=model,
                       hypotheses=hypotheses, chunk=min(chunk, hypotheses), refine=refine)  # fmt: skip
