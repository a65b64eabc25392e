"""The memory budget (``compute.max_bytes``): chunk sizes, and that chunking never changes a result."""

from __future__ import annotations

import dataclasses as dc

import jax
import numpy as np
import pytest

from placechange_jax.config import ClassifierConfig, Config, ConfigError, replace, validate
from placechange_jax.pipeline import make_family
from placechange_jax.predictors import sets as S
from placechange_jax.predictors.train import train_sets
from placechange_jax.runtime import budget


def _csr(counts, seed=0):
    rng = np.random.default_rng(seed)
    desc = rng.integers(0, 256, (sum(counts), 128)).astype(np.uint8)
    return desc, np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)


def test_per_chunk_fits_the_budget_and_stays_in_one_to_cap():
    assert budget.per_chunk(1000, 10_500, cap=64) == 10
    assert budget.per_chunk(1000, 10, cap=64) == 1  # never fewer than one item
    assert budget.per_chunk(1, 10**9, cap=64) == 64
    free = budget.available_bytes()
    assert 0 < free and budget.budget_bytes(None) == pytest.approx(free / 4, rel=0.05)
    assert budget.budget_bytes(123) == 123


def test_match_links_in_budgeted_batches_equal_full_batches():
    desc, offsets = _csr([40, 0, 35, 50, 20, 45, 30, 41], seed=3)
    frames = np.arange(8)
    full = S.match_links(desc, offsets, frames)
    one = S.match_links(desc, offsets, frames, max_bytes=1)  # one pair per batch
    np.testing.assert_array_equal(one, full)
    assert (full >= 0).any()


@pytest.mark.slow  # 8-10 s: the default suite stays near 10 min
def test_train_sets_in_one_place_chunks_equal_one_chunk():
    """Every chunk shares the key and the dual solver's sweeps follow the key alone, so the
    linear SVM bank is bit-identical however compute.max_bytes chunks it (the MLP's places are
    keyed by their index in the bank too, but Adam's best-iterate pick can flip on the last
    bits of a differently shaped compile, as for threads and processes)."""
    rng = np.random.default_rng(0)
    pool = rng.integers(0, 255, (600, 128)).astype(np.uint8)
    p, n = 5, 128
    rows = rng.integers(0, 600, (p, n))
    y = np.where(rng.random((p, n)) < 0.5, 1.0, -1.0).astype(np.float32)
    mask = np.arange(n)[None] < rng.integers(30, n, p)[:, None]
    sets = S.TrainingSets(rows, y * mask, mask)
    cfg = dc.replace(ClassifierConfig(), threads=1)
    family, key = make_family(cfg), jax.random.key(0)
    whole = train_sets(family, pool, sets, cfg, key, "anomaly")
    tiny = train_sets(family, pool, sets, cfg, key, "anomaly", max_bytes=1)
    np.testing.assert_array_equal(tiny.params.w, whole.params.w)
    np.testing.assert_array_equal(tiny.params.b, whole.params.b)
    assert tiny.meta["sizes"] == whole.meta["sizes"]


def test_row_pool_reads_both_tables_without_stacking_them():
    rng = np.random.default_rng(1)
    a = rng.integers(0, 256, (7, 128)).astype(np.uint8)
    b = rng.integers(0, 256, (5, 128)).astype(np.uint8)
    pool = S.RowPool(a, b)
    ref = np.concatenate([a, b])
    rows = rng.integers(0, 12, (3, 9))
    np.testing.assert_array_equal(pool[rows], ref[rows])
    assert pool.shape == ref.shape and len(pool) == 12
    np.testing.assert_array_equal(np.asarray(pool), ref)
    with pytest.raises(ValueError, match="do not stack"):
        S.RowPool(a, b[:, :64])


def test_bad_max_bytes_names_the_setting():
    with pytest.raises(ConfigError, match="compute.max_bytes"):
        validate(replace(Config(), **{"compute.max_bytes": 0}))
