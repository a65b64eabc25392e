"""The place memory (predictors/memory.py) against plain NumPy: coresets, scopes, k, edits."""

from __future__ import annotations

import numpy as np
import pytest

from placechange_jax.predictors.memory import (
    PlaceMemory,
    build_memory,
    coreset_size,
    memory_scores,
    projection,
)
from placechange_jax.predictors.scaling import scale_descriptors
from placechange_jax.ranking.rule import standardise
from placechange_jax.ranking.score import Scorer, anomaly_scores


def _map(rng, frames=12, per_place=3, dim=16):
    """A CSR map of uint8 descriptors: frame f has 5..14 rows, places of ``per_place`` frames."""
    counts = rng.integers(5, 15, size=frames)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    desc = rng.integers(0, 255, size=(offsets[-1], dim), dtype=np.uint8)
    place = np.arange(frames) // per_place
    place[-1] = -1  # a frame outside the map (a query frame)
    return desc, offsets, place, int(place.max()) + 1


def _place_rows(offsets, place, p):
    return np.concatenate(
        [np.arange(offsets[f], offsets[f + 1]) for f in np.flatnonzero(place == p)]
    )


def _kcenter_loop(x: np.ndarray, m: int) -> list[int]:
    """Greedy k-centre in float64: the first row, then the farthest from the chosen ones."""
    chosen = [0]
    d = ((x - x[0]) ** 2).sum(1)
    while len(chosen) < m:
        i = int(np.argmax(d))  # first maximum: ties to the lower index
        chosen.append(i)
        d = np.minimum(d, ((x - x[i]) ** 2).sum(1))
    return sorted(chosen)


def test_full_memory_is_each_places_own_rows():
    desc, offsets, place, n = _map(np.random.default_rng(0))
    mem = build_memory(desc, offsets, place, n)
    assert mem.n_places == n and mem.rows.dtype == np.uint8
    for p in range(n):
        rows = _place_rows(offsets, place, p)
        np.testing.assert_array_equal(mem.rows[mem.offsets[p] : mem.offsets[p + 1]], desc[rows])
    assert mem.nbytes() == mem.rows.nbytes + mem.offsets.nbytes


@pytest.mark.parametrize("coreset", [0.5, 0.25, 0.05])
def test_coreset_is_greedy_k_centre_per_place(coreset):
    desc, offsets, place, n = _map(np.random.default_rng(1))
    mem = build_memory(desc, offsets, place, n, coreset=coreset)
    for p in range(n):
        rows = _place_rows(offsets, place, p)
        m = coreset_size(len(rows), coreset)
        assert mem.sizes()[p] == m == max(1, int(np.ceil(coreset * len(rows))))
        x = (scale_descriptors(desc[rows], "l2") @ projection(desc.shape[1])).astype(np.float64)
        want = desc[rows[_kcenter_loop(x, m)]]
        np.testing.assert_array_equal(mem.rows[mem.offsets[p] : mem.offsets[p + 1]], want)


def _brute(mem: PlaceMemory, x, mask, place, k, scope):
    out = np.zeros(mask.shape)
    for i, p in enumerate(place):
        near = [p] if scope == "place" else [q for q in (p - 1, p, p + 1) if 0 <= q < mem.n_places]
        rows = np.concatenate([mem.rows[mem.offsets[q] : mem.offsets[q + 1]] for q in near])
        m = scale_descriptors(rows, "l2").astype(np.float64)
        for j in np.flatnonzero(mask[i]):
            d = np.sqrt(((m - x[i, j]) ** 2).sum(1))
            out[i, j] = np.sort(d)[: min(k, len(d))].mean()
    return out


@pytest.mark.parametrize(
    "k, scope", [(1, "place"), (3, "place"), (1, "neighbours"), (3, "neighbours")]
)
def test_memory_scores_vs_brute_force(k, scope):
    rng = np.random.default_rng(2)
    desc, offsets, place, n = _map(rng)
    mem = build_memory(desc, offsets, place, n, coreset=0.5)
    q, f = 5, 9
    x = scale_descriptors(rng.integers(0, 255, size=(q, f, desc.shape[1])), "l2")
    mask = np.arange(f)[None] < rng.integers(1, f + 1, size=q)[:, None]
    x = x * mask[..., None]
    sel = np.array([0, 3, 1, n - 1, 0])
    got = memory_scores(mem, x, mask, sel, k=k, scope=scope, m_chunk=8)
    np.testing.assert_allclose(got, _brute(mem, x, mask, sel, k, scope), rtol=2e-4, atol=2e-5)
    assert (got[~mask] == 0).all()


def test_neighbours_stay_in_their_own_map():
    desc, offsets, place, n = _map(np.random.default_rng(3))
    mem = build_memory(desc, offsets, place, n)
    x = scale_descriptors(desc[:4][None], "l2")
    mask = np.ones((1, 4), bool)
    one_map = memory_scores(mem, x, mask, [1], scope="neighbours")
    # places 0 and 1 from one map, 2.. from another: place 1's neighbours are only place 0
    source = np.where(np.arange(n) < 2, 0, 1)
    cut = memory_scores(mem, x, mask, [1], scope="neighbours", source=source)
    two = PlaceMemory(*build_memory(desc, offsets, np.where(place < 2, place, -1), 2))
    np.testing.assert_allclose(cut, memory_scores(two, x, mask, [1], scope="neighbours"), rtol=1e-6)
    assert (cut >= one_map - 1e-6).all()  # fewer rows never bring a neighbour nearer


def test_take_and_concat_keep_each_places_rows():
    desc, offsets, place, n = _map(np.random.default_rng(4))
    mem = build_memory(desc, offsets, place, n, coreset=0.5)
    sub = mem.take([2, 0])
    np.testing.assert_array_equal(sub.sizes(), mem.sizes()[[2, 0]])
    np.testing.assert_array_equal(
        sub.rows[: sub.offsets[1]], mem.rows[mem.offsets[2] : mem.offsets[3]]
    )
    both = mem.take([0]).concat(mem.take(np.arange(1, n)))
    np.testing.assert_array_equal(both.rows, mem.rows)
    np.testing.assert_array_equal(both.offsets, mem.offsets)


def test_fused_is_the_sum_of_standardised_scores():
    rng = np.random.default_rng(5)
    s = rng.normal(size=(3, 7))
    mask = np.arange(7)[None] < np.array([[7], [4], [1]])
    z = standardise(s, mask)
    for i in range(3):
        v = s[i, mask[i]]
        want = (v - v.mean()) / (v.std() if v.std() > 0 else 1.0)
        np.testing.assert_allclose(z[i, mask[i]], want, rtol=1e-5, atol=1e-6)
    assert (z[~mask] == 0).all()
    with pytest.raises(ValueError, match="anomaly.scorer"):
        anomaly_scores(Scorer("nearest"), None, mask, [0])
