"""The orbax-checkpointed classifier bank: round trip, half-written refusal, add/remove places."""

from __future__ import annotations

import numpy as np
import pytest

from placechange_jax.bank import (
    BankError,
    ClassifierBank,
    load_bank,
    remove_places,
    replace_places,
    save_bank,
)


def _bank(p=5, d=8):
    rng = np.random.default_rng(0)
    params = {
        "w": rng.standard_normal((p, d)).astype(np.float32),
        "b": rng.standard_normal(p).astype(np.float32),
    }
    return ClassifierBank(
        "linear_svm", params, np.array([True] * (p - 1) + [False]), "l2", {"what": "anomaly"}
    )


def _leaves(params):
    return {k: np.asarray(v) for k, v in params.items()}


def test_round_trip(tmp_path):
    bank = _bank()
    save_bank(tmp_path / "bank", bank)
    back = load_bank(tmp_path / "bank")
    assert back.family == "linear_svm" and back.scaling == "l2" and back.meta == {"what": "anomaly"}
    np.testing.assert_array_equal(back.trained, bank.trained)
    for k, v in _leaves(bank.params).items():
        np.testing.assert_array_equal(np.asarray(back.params[k]), v)
    assert back.nbytes() == 5 * 8 * 4 + 5 * 4


def test_half_written_checkpoint_is_refused(tmp_path):
    save_bank(tmp_path / "bank", _bank())
    (tmp_path / "bank" / "meta.json").unlink()  # as if the run died before the last write
    with pytest.raises(BankError, match="half-written"):
        load_bank(tmp_path / "bank")


def test_remove_and_replace_places():
    bank = _bank()
    smaller = remove_places(bank, [1, 3])
    np.testing.assert_array_equal(np.asarray(smaller.params["w"]), bank.params["w"][[0, 2, 4]])
    assert smaller.n_places == 3
    new = {"w": np.zeros((1, 8), np.float32), "b": np.ones(1, np.float32)}
    upd = replace_places(bank, [4], new, [True])
    assert upd.trained.all() and float(np.asarray(upd.params["b"])[4]) == 1.0
    np.testing.assert_array_equal(np.asarray(upd.params["w"])[:4], bank.params["w"][:4])
