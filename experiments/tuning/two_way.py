"""Run: ``python -m experiments.tuning.two_way 100 101 [--align] [--frames H] [--gate T]
[-- OVERRIDES]``.

Two-way novelty (issue 30's "where things stand"): what the query no longer shows. Scored once
per validation set, each query's reference map frame (and, with ``--frames H``, the ``2H`` other
frames of its place nearest to it) is matched back against the query. Every map feature's
evidence is its distance to its nearest query feature less its distance to the nearest feature
of the four other frames of its place nearest to it by index (the ``diff``: a leaf no frame of
the place sees twice is no news). The evidence is spread over the query's features by a Gaussian
(σ px) around each map keypoint (raw image coordinates; ``--align``: mapped into the query by
the geometry-verified memory's RANSAC homographies), also as centre-surround (at σ less at
128 px), z-scored over the query and added to the change score at weight w (in units of the
score's own spread over the query); ``--gate T`` adds it only to the queries whose reference
frame's median evidence lies below ``T``. Each form is then ranked the shipped way
(``ranking.order`` with the run's head); ``past head`` keeps the shipped head and ranks the
survivors after it by the form; ``in head`` keeps the rest and re-orders only the shipped
head by its score plus w · the evidence's z (what became the default's ``head.absent_weight``,
ranking/absent.py: the eighth and ninth passes ran before it and the head of 20, so
``-- head.size=10 head.absent_weight=0`` gives their base). Prints each set's median evidence per query and the metrics of
``rule_forms.report``, paired against the shipped default. About 1–2 min per city warm. Never
run on the report sets.
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from experiments.tuning.rule_forms import evaluated, report
from experiments.tuning.top1_failures import cities_and_overrides, scored_city_stages
from placechange_jax import ranking
from placechange_jax.ops.memory import knn_distances
from placechange_jax.ranking import Head, Rule, query_descriptors
from placechange_jax.ranking.absent import spread
from placechange_jax.ranking.geometry import _fit_models
from placechange_jax.ranking.head import absent_order, below_head
from placechange_jax.ranking.rule import survivors

BASE = "default"
SIGMAS, WEIGHTS, SURROUND = (32.0, 64.0), (0.5, 1.0), 128.0
HEAD_WEIGHTS = (0.5, 1.0, 2.0)  # "in head": the evidence only re-orders the shipped head


# the head's kernels (ranking/absent.py): the memory's k-NN kernel, the spread


@jax.jit
def _nearest(a, am, b, bm):
    """(Q, R) each valid row of ``a[i]``'s distance to its nearest valid row of ``b[i]``; NaN for
    an invalid row or no valid row in ``b[i]``."""
    q, m, d = b.shape
    rows = jnp.arange(q * m, dtype=jnp.int32).reshape(q, m)
    dist = knn_distances(a, am, b.reshape(q * m, d), rows, bm)
    return jnp.where(am & jnp.isfinite(dist), dist, jnp.nan)


_spread = jax.jit(lambda e, p, q, sigma: jax.lax.map(lambda t: spread(*t, sigma), (e, p, q)))


def place_frames(refs, of_frame, n: int) -> np.ndarray:
    """(Q, n) the ``n`` frames of each reference frame's place nearest to it by index (itself
    first; −1 where the place has fewer)."""
    out = np.full((len(refs), n), -1)
    for i, r in enumerate(refs):
        same = np.flatnonzero(of_frame == of_frame[r])
        near = same[np.argsort(np.abs(same - r), kind="stable")][:n]
        out[i, : len(near)] = near
    return out


def _homographies(frames: list, b) -> tuple[list[np.ndarray], float]:
    """Each used frame's keypoints mapped into its query by the geometry-verified memory's own
    fits (``ranking.geometry._fit_models``: mutual-NN matches, a RANSAC homography at its
    defaults, 4 px and ≥ 15 inliers; NaN where the fit fails), and the share of ok fits.
    ``frames``: per used frame, ``(descriptors (Q, N, D), mask (Q, N), keypoints (Q, N, 2))``."""
    q, k = b.x.shape[0], len(frames)
    n = max(x.shape[1] for x, _, _ in frames)
    pad = lambda a: np.pad(np.asarray(a), [(0, 0), (0, n - a.shape[1])] + [(0, 0)] * (a.ndim - 2))  # noqa: E731
    x = np.stack([pad(x) for x, _, _ in frames], 1)  # (Q, K, N, D)
    xy = np.stack([pad(p) for _, _, p in frames], 1)  # (Q, K, N, 2)
    mask = np.stack([pad(m) for _, m, _ in frames], 1)
    rows = np.arange(q * k * n, dtype=np.int32).reshape(q, k, n)  # the frames' rows, in order
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(0), i))(jnp.arange(q))
    models, ok = _fit_models(keys, jnp.asarray(b.x), jnp.asarray(b.mask),
                             jnp.nan_to_num(jnp.asarray(b.xy, jnp.float32)), jnp.asarray(rows),
                             jnp.asarray(mask), jnp.asarray(x.reshape(-1, x.shape[-1])),
                             jnp.asarray(xy.reshape(-1, 2)), 4.0, 15, kind="homography",
                             hypotheses=500, ratio=None, chunk=64, batch_size=1)  # fmt: skip
    h, ok = np.asarray(models), np.asarray(ok)  # (Q, K, 3, 3), (Q, K)
    out = []
    for j, (_, _, p) in enumerate(frames):
        ph = np.concatenate([p, np.ones_like(p[..., :1])], -1) @ np.swapaxes(h[:, j], 1, 2)
        z = ph[..., 2:]
        mapped = ph[..., :2] / np.where(np.abs(z) > 1e-9, z, 1e-9)
        out.append(np.where(ok[:, j, None, None], mapped, np.nan))
    return out, float(ok.mean())


def evidence(b, sift, of_frame, scaling: str, frames: int, align: bool) -> tuple:
    """``(e, p, ok share, level)``: the ``diff`` evidence of every used map feature (Q, N) and its
    position in the query (Q, N, 2), the used frames' features side by side (the reference
    frame's first), and each query's median evidence over its reference frame."""
    used = place_frames(np.asarray(b.refs), of_frame, 2 * frames + 1)
    xq, mq = jnp.asarray(b.x), jnp.asarray(b.mask)
    es, fr = [], []
    for k in range(used.shape[1]):
        f = np.where(used[:, k] >= 0, used[:, k], used[:, 0])
        xm, pm = query_descriptors(sift, f, scaling)
        mm = jnp.asarray(pm.mask & (used[:, k] >= 0)[:, None])
        seen = np.asarray(_nearest(xm, mm, xq, mq))
        # what the place's own frames show: the four other frames of f's place nearest to it
        own = place_frames(f, of_frame, 5)[:, 1:]
        xo, po = query_descriptors(sift, np.where(own >= 0, own, f[:, None]).reshape(-1), scaling)
        xo = xo.reshape(len(f), -1, xo.shape[-1])
        mo = (po.mask.reshape(len(f), 4, -1) & (own >= 0)[..., None]).reshape(len(f), -1)
        es.append(seen - np.asarray(_nearest(xm, mm, xo, jnp.asarray(mo))))
        fr.append((xm, mm, np.asarray(pm.keypoints[..., :2], np.float32)))
    ps, ok = _homographies(fr, b) if align else ([p for _, _, p in fr], None)
    with np.errstate(all="ignore"):  # a query whose reference frame has no feature: NaN
        level = np.nanmedian(es[0], 1)  # (Q,) the reference frame's median evidence
    return np.concatenate(es, 1), np.concatenate(ps, 1), ok, level


def forms(s, rule: Rule, head: Head, mask, xy, e, p, gate) -> dict[str, np.ndarray]:
    """{name: (Q, F) ranking scores}: the shipped default (``ranking.order`` with the run's
    head), then each evidence, weight and σ, over the whole ranking and past the head only.
    ``gate`` (Q,) bool: the queries that take the evidence."""
    ranked = lambda a: ranking.order(s._replace(anomaly=a), rule, mask, head, xy).score  # noqa: E731
    a = np.asarray(s.anomaly, np.float32)
    shipped = ranked(a)
    keep = np.asarray(survivors(rule, s.nuisance, mask))
    spread_a = np.nanstd(np.where(mask, a, np.nan), 1, keepdims=True)
    out = {BASE: shipped}
    spread = {g: np.asarray(_spread(*map(jnp.asarray, (e, p, xy)), g)) for g in (*SIGMAS, SURROUND)}
    # the evidence itself at each σ, and centre-surround: a hole in a region the query matches
    # stands out, a region it matches nowhere (another season, another side of the path) not
    evidences = {f"s{g:g}": spread[g] for g in SIGMAS}
    evidences.update({f"s{g:g}-{SURROUND:g}": spread[g] - spread[SURROUND] for g in SIGMAS})
    for name, r in evidences.items():
        rm = np.where(mask, r, np.nan)
        mean, sd = np.nanmean(rm, 1, keepdims=True), np.nanstd(rm, 1, keepdims=True)
        z = np.nan_to_num((r - mean) / np.maximum(sd, 1e-6))  # a query without evidence: 0
        for w in WEIGHTS:
            take = mask & gate[:, None]
            a2 = np.where(take, a + w * spread_a * z, a).astype(np.float32)
            out[f"{name} w{w:g}"] = ranked(a2)
            # the shipped head (its features, values and order), the rest from the evidence
            out[f"{name} w{w:g} past head"] = below_head(shipped, ranked(a2), keep, head.size)
        if name in (f"s{g:g}" for g in SIGMAS):
            for w in HEAD_WEIGHTS:
                zg = np.where(gate[:, None], z, 0.0)
                out[f"{name} w{w:g} in head"] = absent_order(shipped, zg, keep, head.size, w)
    return out


def _city(city: int, extra: list[str], frames: int, align: bool, gate: float):
    cfg, _, feats, places, _, b, s = scored_city_stages(city, extra)
    rule = Rule.of_config(cfg.nuisance)
    ranked = ranking.order(s, rule, b.mask)  # the rule's survivors (the head off)
    mask = np.asarray(b.mask)
    xy = np.nan_to_num(np.asarray(b.xy, np.float32))
    e, p, ok, level = evidence(b, feats.sift, np.asarray(places.of_frame),
                               cfg.classifier.scaling, frames, align)  # fmt: skip
    on = level < gate  # NaN (no evidence) is never below
    q10, q50, q90 = np.nanpercentile(level, [10, 50, 90])
    print(f"set {city}: the reference frame's median evidence per query {q50:.3f} (10-90 %: "
          f"{q10:.3f}-{q90:.3f}); {on.mean():.0%} of the queries below --gate {gate:g}"
          + ("" if ok is None else f"; homography ok for {ok:.0%} of the (query, frame) pairs"),
          flush=True)  # fmt: skip
    scores = forms(s, rule, Head.of_config(cfg.head), mask, xy, e, p, on)
    return {name: evaluated(b, ranked, score, city) for name, score in scores.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--align", action="store_true", help="map keypoints by a RANSAC homography")
    ap.add_argument("--frames", type=int, default=0, help="place frames each side of the ref")
    ap.add_argument("--gate", type=float, default=np.inf,
                    help="the evidence only for queries whose median evidence lies below this")  # fmt: skip
    args, extra = cities_and_overrides(ap)
    report([_city(c, extra, args.frames, args.align, args.gate) for c in args.cities], BASE)


if __name__ == "__main__":
    main()
