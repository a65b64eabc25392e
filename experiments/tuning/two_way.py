"""Run: ``python -m experiments.tuning.two_way 100 101 [--align] [--frames H] [-- OVERRIDES]``.

Two-way novelty (issue 30's "where things stand"): what the query no longer shows. Scored once
per validation set, each query's reference map frame (and, with ``--frames H``, the ``H``
frames of its place nearest to it on each side) is matched back against the query: every map
feature's distance to its nearest query feature, less its distance to the nearest feature of
the neighbouring map frames of the same place (the ``diff`` the place's own frames already show:
a leaf no frame sees twice is no news; the four other frames of the place nearest by index). That evidence is spread over the query's features by a
Gaussian (σ px) around each map keypoint (``--align``: mapped into the query by a RANSAC
homography on mutual-NN matches; raw image coordinates otherwise), z-scored over the query and
added to the change score at weight λ (in units of the score's own spread over the query);
also centre-surround, the evidence at σ less the evidence at 128 px.
Each form keeps the shipped ranking after it (the rule, the head of 10 by support, the blend past
it); ``past head`` keeps the shipped head and re-ranks only the survivors after it. Prints the
metrics of ``rule_forms.report``, paired against the shipped default. About 2 min per city warm.
Never run on the report sets.
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from experiments.tuning.rule_forms import evaluated, report
from experiments.tuning.top1_failures import cities_and_overrides, scored_city_stages
from placechange_jax import ranking
from placechange_jax.ops.matching import mutual_nn_batch
from placechange_jax.ops.ransac import matched_points, ransac
from placechange_jax.ranking import Head, Rule, query_descriptors
from placechange_jax.ranking.head import below_head, head_order, rest_scores
from placechange_jax.ranking.rule import ranking_scores

BASE = "default"
SIGMAS, WEIGHTS, SURROUND = (32.0, 64.0), (0.5, 1.0), 128.0


@jax.jit
def _nearest(a, a_mask, b, b_mask):
    """(Q, N) each valid row of ``a[i]``'s distance to its nearest valid row of ``b[i]`` (NaN:
    an invalid row, or none in ``b[i]``)."""

    def one(t):
        a, am, b, bm = t
        d = (a * a).sum(1)[:, None] + (b * b).sum(1)[None] - 2.0 * a @ b.T
        d = jnp.where(bm[None], d, jnp.inf).min(1)
        return jnp.where(am & jnp.isfinite(d), jnp.sqrt(jnp.maximum(d, 0.0)), jnp.nan)

    return jax.lax.map(one, (a, a_mask, b, b_mask))


@jax.jit
def _spread(e, p, q, sigma):
    """(Q, F) the Gaussian-weighted mean of the evidence ``e`` (Q, N; NaN: none) placed at ``p``
    (Q, N, 2) around each query keypoint ``q`` (Q, F, 2), shrunk to the query's median by one
    unit of weight (no map keypoint near: the median)."""

    def one(t):
        e, p, q = t
        ok = jnp.isfinite(e) & jnp.isfinite(p).all(1)
        e0, p0 = jnp.where(ok, e, 0.0), jnp.where(ok[:, None], p, 0.0)
        prior = jnp.nanmedian(jnp.where(ok, e, jnp.nan))
        d2 = ((q[:, None, :] - p0[None]) ** 2).sum(-1)
        w = jnp.where(ok[None], jnp.exp(-d2 / (2.0 * sigma**2)), 0.0)
        return ((w * e0[None]).sum(1) + prior) / (w.sum(1) + 1.0)

    return jax.lax.map(one, (e, p, q))


def place_frames(refs, of_frame, n: int) -> np.ndarray:
    """(Q, n) the ``n`` frames of each reference frame's place nearest to it by index (itself
    first; −1 where the place has fewer)."""
    out = np.full((len(refs), n), -1)
    for i, r in enumerate(refs):
        same = np.flatnonzero(of_frame == of_frame[r])
        near = same[np.argsort(np.abs(same - r), kind="stable")][:n]
        out[i, : len(near)] = near
    return out


def _homographies(xm, mm, xy_m, b, seed: int):
    """Map keypoints ``xy_m`` (Q, N, 2) into each query by a RANSAC homography on mutual-NN
    matches (NaN where the fit fails) and the share of ok fits."""
    n = max(xm.shape[1], b.x.shape[1])
    pad = lambda a: jnp.pad(a, [(0, 0), (0, n - a.shape[1])] + [(0, 0)] * (a.ndim - 2))  # noqa: E731
    qxy = jnp.nan_to_num(jnp.asarray(b.xy, jnp.float32))
    match = mutual_nn_batch(pad(xm), pad(jnp.asarray(b.x)), pad(mm), pad(jnp.asarray(b.mask)))
    src, dst, valid = matched_points(pad(jnp.asarray(xy_m)), pad(qxy), match)
    fit = ransac(jax.random.key(seed), src, dst, valid, threshold=8.0, hypotheses=256,
                 min_inliers=12)  # fmt: skip
    h, ok = np.asarray(fit.model), np.asarray(fit.ok)
    ph = np.concatenate([xy_m, np.ones_like(xy_m[..., :1])], -1) @ np.swapaxes(h, 1, 2)
    z = ph[..., 2:]
    mapped = ph[..., :2] / np.where(np.abs(z) > 1e-9, z, 1e-9)
    return np.where(ok[:, None, None], mapped, np.nan), float(ok.mean())


def evidence(b, sift, of_frame, scaling: str, frames: int, align: bool) -> tuple:
    """``(e, p, ok share)``: the ``diff`` evidence of every used map feature (Q, N) and its
    position in the query (Q, N, 2), the used frames' features side by side."""
    used = place_frames(np.asarray(b.refs), of_frame, 2 * frames + 1)
    xq, mq = jnp.asarray(b.x), jnp.asarray(b.mask)
    es, ps, oks = [], [], []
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
        e = seen - np.asarray(_nearest(xm, mm, xo, jnp.asarray(mo)))
        xy = np.asarray(pm.keypoints[..., :2], np.float32)
        if align:
            xy, ok = _homographies(xm, mm, xy, b, k)
            oks.append(ok)
        es.append(e)
        ps.append(xy)
    return np.concatenate(es, 1), np.concatenate(ps, 1), (np.mean(oks) if oks else None)


def forms(s, rule: Rule, keep, mask, xy, e, p) -> dict[str, np.ndarray]:
    """{name: (Q, F) ranking scores}: the shipped default, then each weight and σ."""
    head = Head(10, 32.0, rest_weight=0.25, rest_sigma=16.0)  # the shipped ranking

    def shipped(a, head_from=None):
        h = ranking_scores(rule, a if head_from is None else head_from, s.nuisance, mask)
        rest = ranking_scores(rule, rest_scores(head, a, mask, xy), s.nuisance, mask)
        return below_head(head_order(head, h, keep, xy), np.asarray(rest), keep, head.size)

    a = np.asarray(s.anomaly, np.float32)
    spread_a = np.nanstd(np.where(mask, a, np.nan), 1, keepdims=True)
    out = {BASE: shipped(a)}
    spread = {s: np.asarray(_spread(*map(jnp.asarray, (e, p, xy)), s)) for s in (*SIGMAS, SURROUND)}
    # the evidence itself at each σ, and centre-surround: a hole in a region the query matches
    # stands out, a region it matches nowhere (another season, another side of the path) not
    evidences = {f"s{s:g}": spread[s] for s in SIGMAS}
    evidences.update({f"s{s:g}-{SURROUND:g}": spread[s] - spread[SURROUND] for s in SIGMAS})
    for name, r in evidences.items():
        rm = np.where(mask, r, np.nan)
        mean, sd = np.nanmean(rm, 1, keepdims=True), np.nanstd(rm, 1, keepdims=True)
        z = np.nan_to_num((r - mean) / np.maximum(sd, 1e-6))  # a query without evidence: 0
        for w in WEIGHTS:
            a2 = np.where(mask, a + w * spread_a * np.where(mask, z, 0.0), a).astype(np.float32)
            out[f"{name} w{w:g}"] = shipped(a2)
            out[f"{name} w{w:g} past head"] = shipped(a2, head_from=a)
    return out


def _city(city: int, extra: list[str], frames: int, align: bool):
    cfg, _, feats, places, _, b, s = scored_city_stages(city, extra)
    rule = Rule.of_config(cfg.nuisance)
    ranked = ranking.order(s, rule, b.mask)  # the rule's survivors (the head off)
    keep, mask = np.asarray(ranked.keep), np.asarray(b.mask)
    xy = np.nan_to_num(np.asarray(b.xy, np.float32))
    e, p, ok = evidence(b, feats.sift, np.asarray(places.of_frame), cfg.classifier.scaling,
                        frames, align)  # fmt: skip
    if ok is not None:
        print(f"set {city}: homography ok for {ok:.0%} of the (query, frame) pairs", flush=True)
    return {name: evaluated(b, ranked, score, city)
            for name, score in forms(s, rule, keep, mask, xy, e, p).items()}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--align", action="store_true", help="map keypoints by a RANSAC homography")
    ap.add_argument("--frames", type=int, default=0, help="place frames each side of the ref")
    args, extra = cities_and_overrides(ap)
    report([_city(c, extra, args.frames, args.align) for c in args.cities], BASE)


if __name__ == "__main__":
    main()
