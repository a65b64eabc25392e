"""``experiments/tuning/bench_query_stage.py``'s base-tree helpers: another version's module
loaded beside ours, and the difference it prints."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np


def test_a_base_module_is_loaded_apart_from_ours_and_runs(tmp_path):
    from experiments.tuning.bench_query_stage import _load_base
    from placechange_jax.ranking import Head
    from placechange_jax.ranking import head as ours

    copy = tmp_path / "head.py"
    shutil.copy(Path(ours.__file__), copy)
    copy.write_text(copy.read_text() + "\nBASE_COPY = True\n")  # another version
    base = _load_base(str(copy), "placechange_jax.ranking")
    assert base is not ours and base.BASE_COPY and not hasattr(ours, "BASE_COPY")
    rng = np.random.default_rng(0)
    a, xy = rng.normal(size=(2, 30)).astype(np.float32), rng.uniform(0, 50, (2, 30, 2))
    valid = np.ones((2, 30), bool)
    head = Head(5, rest_weight=0.5, rest_sigma=10.0)
    np.testing.assert_allclose(base.rest_scores(head, a, valid, xy),
                               ours.rest_scores(head, a, valid, xy), atol=1e-6)  # fmt: skip


def test_largest_difference_reads_nan_as_equal():
    from experiments.tuning.bench_query_stage import _largest_difference

    a = np.array([1.0, np.nan, 3.0])
    assert _largest_difference(a, a.copy()) == "same bits"
    assert _largest_difference(a, a + [0.0, 0.0, 2e-5]) == "largest difference 2.0e-05"
