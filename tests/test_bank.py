"""The orbax-checkpointed classifier bank: round trip, half-written refusal, add/remove places."""

from __future__ import annotations

import numpy as np
import pytest

from placechange_jax.bank import (
    Bank,
    BankError,
    ClassifierBank,
    PlaceIndex,
    Track,
    load_bank,
    remove_places,
    replace_places,
    save_bank,
)
from placechange_jax.ops.svm import SVMParams
from placechange_jax.predictors.families import linear_svm, mlp
from placechange_jax.ranking.score import score_queries

D = 8


def _bank(p=5, d=D):
    rng = np.random.default_rng(0)
    params = SVMParams(
        rng.standard_normal((p, d)).astype(np.float32), rng.standard_normal(p).astype(np.float32)
    )
    flags = np.array([True] * (p - 1) + [False])
    return ClassifierBank("linear_svm", params, flags, "l2", {"what": "anomaly"})


def test_round_trip(tmp_path):
    bank = _bank()
    save_bank(tmp_path / "bank", bank)
    back = load_bank(tmp_path / "bank", linear_svm(), D)
    assert back.family == "linear_svm" and back.scaling == "l2" and back.meta == {"what": "anomaly"}
    np.testing.assert_array_equal(back.trained, bank.trained)
    assert isinstance(back.params, SVMParams)
    np.testing.assert_array_equal(np.asarray(back.params.w), bank.params.w)
    np.testing.assert_array_equal(np.asarray(back.params.b), bank.params.b)
    assert back.nbytes() == 5 * 8 * 4 + 5 * 4
    # the loaded bank scores queries exactly like the one in memory
    x = np.random.default_rng(1).standard_normal((3, 4, D)).astype(np.float32)
    place = np.array([0, 4, 2])
    family = linear_svm()
    np.testing.assert_allclose(
        score_queries(family, back, x, place), score_queries(family, bank, x, place)
    )
    with pytest.raises(BankError, match="not mlp"):
        load_bank(tmp_path / "bank", mlp(), D)


@pytest.mark.slow
def test_mlp_bank_round_trip(tmp_path):
    import jax

    family = mlp(hidden=4)
    keys = jax.random.split(jax.random.key(0), 3)
    params = jax.vmap(lambda k: family.init(k, D))(keys)
    bank = ClassifierBank("mlp", params, np.ones(3, bool), "l2", {})
    save_bank(tmp_path / "mlp", bank)
    back = load_bank(tmp_path / "mlp", family, D)
    x = np.random.default_rng(2).standard_normal((2, 5, D)).astype(np.float32)
    np.testing.assert_allclose(
        score_queries(family, back, x, np.array([2, 0])),
        score_queries(family, bank, x, np.array([2, 0])),
        rtol=1e-6,
    )


def test_half_written_checkpoint_is_refused(tmp_path):
    save_bank(tmp_path / "bank", _bank())
    (tmp_path / "bank" / "meta.json").unlink()  # as if the run died before the last write
    with pytest.raises(BankError, match="half-written"):
        load_bank(tmp_path / "bank", linear_svm(), D)


def test_remove_and_replace_places():
    bank = _bank()
    smaller = remove_places(bank, [1, 3])
    np.testing.assert_array_equal(np.asarray(smaller.params.w), bank.params.w[[0, 2, 4]])
    assert smaller.n_places == 3
    new = SVMParams(np.zeros((1, D), np.float32), np.ones(1, np.float32))
    upd = replace_places(bank, [4], new, [True])
    assert upd.trained.all() and float(np.asarray(upd.params.b)[4]) == 1.0
    np.testing.assert_array_equal(np.asarray(upd.params.w)[:4], bank.params.w[:4])


def test_a_bank_recorded_with_classifier_workers_still_retrains(tmp_path):
    # Banks trained while the worker-process pool existed record `classifier.workers`; the
    # option is gone, and `placechange-bank add/retrain` must still read their config.
    import dataclasses
    import json
    import types

    from placechange_jax.apps.bank import bank_config
    from placechange_jax.config import Config, DatasetConfig, PathsConfig

    recorded = json.loads(json.dumps(dataclasses.asdict(Config())))
    recorded["classifier"]["workers"] = "processes"
    old = types.SimpleNamespace(manifest={"config": recorded})
    paths = PathsConfig(root=str(tmp_path), data_dir=str(tmp_path), cache_dir=str(tmp_path))
    cfg = bank_config(old, DatasetConfig(), paths, None)
    assert cfg.classifier == Config().classifier


def _carried(k: int, seed: int, name: str = "city") -> Bank:
    """A carried bank of ``k`` places of source ``name`` (no training: seeded parameters)."""
    rng = np.random.default_rng(seed)
    params = SVMParams(rng.standard_normal((k, D)).astype(np.float32),
                       rng.standard_normal(k).astype(np.float32))  # fmt: skip
    anomaly = ClassifierBank("linear_svm", params, np.ones(k, bool), "l2", {})
    first = np.arange(k, dtype=np.int64) * 10
    places = PlaceIndex(rng.standard_normal((k, 2)), rng.standard_normal((k, 2)),
                        np.zeros((k, 4, 3), np.float16), np.stack([first, first + 5, first + 9], 1),
                        np.zeros(k, np.int32))  # fmt: skip
    track = Track(rng.standard_normal((3 * k, 2)), np.repeat(np.arange(k), 3).astype(np.int32))
    manifest = {"format": 1, "dim": D, "scaling": "l2", "sources": [{"name": name}],
                "classifier": {"family": "linear_svm", "loss": "hinge", "hidden": 64},
                "nuisance": {"family": "linear_svm"},
                "extractor": {"sift": {"identity": "s"}, "lcf": {"identity": "l"}}}  # fmt: skip
    return Bank(anomaly, None, places, track, manifest)


def test_retrain_takes_each_named_place_once():
    """placechange-bank retrain places=[1,1,2]: places 1 and 2 replaced, the bank as large as
    before (a place named twice was joined twice: one place more)."""
    from placechange_jax.apps.bank import retrain
    from placechange_jax.config import ConfigError

    bank, new = _carried(4, 0), _carried(4, 1)
    out = retrain(bank, new, places=[1, 1, 2])
    assert out.n_places == 4 and len(out.track.place) == 12
    w, old, fresh = (np.asarray(b.anomaly.params.w) for b in (out, bank, new))
    np.testing.assert_array_equal(w[[0, 3]], old[[0, 3]])
    np.testing.assert_array_equal(w[[1, 2]], fresh[[1, 2]])
    np.testing.assert_array_equal(np.asarray(retrain(bank, new).anomaly.params.w), fresh)
    with pytest.raises(ConfigError, match=r"places=\[7\]: not places of 'city'"):
        retrain(bank, new, places=[1, 7])


# ----------------------------------------------------------------------------- memory banks


def _memory_bank(k: int = 3, novelty: bool = True) -> Bank:
    """A carried bank whose change scorer is the place memory (frames, keypoints, self-novelty,
    neighbour distances)."""
    import dataclasses

    from placechange_jax.bank import BANK_DIR_FORMAT
    from placechange_jax.config import ClassifierConfig
    from placechange_jax.predictors.memory import build_memory
    from placechange_jax.ranking.absent import FRAMES, neighbour_distances

    rng = np.random.default_rng(7)
    counts = rng.integers(3, 7, size=3 * k)  # three frames per place
    offsets = np.concatenate([[0], np.cumsum(counts)])
    desc = rng.integers(0, 255, size=(offsets[-1], D), dtype=np.uint8)
    keypoints = rng.random((offsets[-1], 5)).astype(np.float32)
    place = np.repeat(np.arange(k), 3)
    memory = build_memory(desc, offsets, place, k, keypoints=keypoints,
                          gap=2 if novelty else None)  # fmt: skip
    memory = memory._replace(near=neighbour_distances(memory, "l2"), near_frames=FRAMES)
    first = np.arange(k, dtype=np.int64) * 3
    places = PlaceIndex(rng.standard_normal((k, 2)), rng.standard_normal((k, 2)),
                        np.zeros((k, 4, 3), np.float16), np.stack([first, first + 1, first + 2], 1),
                        np.zeros(k, np.int32))  # fmt: skip
    track = Track(rng.standard_normal((3 * k, 2)), place.astype(np.int32))
    manifest = {"format": BANK_DIR_FORMAT, "dim": D, "scaling": "l2", "sources": [{"name": "m"}],
                "classifier": dataclasses.asdict(ClassifierConfig()), "nuisance": {"tn": 0.0},
                "anomaly": {"scorer": "memory", "k": 1, "scope": "place", "coreset": 1.0},
                "extractor": {"sift": {"identity": "s"},
                              "lcf": {"identity": "l", "grid_shape": [2, 2], "dim": 3}},
                "config": {}}  # fmt: skip
    return Bank(None, None, places, track, manifest, memory)


def _queries(rng, q=3, f=5):
    from placechange_jax.predictors.scaling import scale_descriptors

    x = scale_descriptors(rng.integers(0, 255, size=(q, f, D)), "l2")
    return x, np.ones((q, f), bool), np.arange(q) % 3


def test_memory_bank_round_trip_keeps_frames_keypoints_and_novelty(tmp_path):
    from placechange_jax import bank as B
    from placechange_jax.bank.info import info
    from placechange_jax.predictors.memory import PER_ROW, memory_scores

    bank = _memory_bank()
    B.save(tmp_path / "bank", bank, op="by hand")
    back = B.load(tmp_path / "bank")
    for f in ("rows", "offsets", *PER_ROW):
        np.testing.assert_array_equal(getattr(back.memory, f), getattr(bank.memory, f))
    assert (back.memory.gap, back.memory.novelty_k) == (2, 1)
    assert back.memory.near_frames == 4 and np.isfinite(back.memory.near).all()
    per_row = sum(getattr(bank.memory, f).nbytes for f in PER_ROW)
    assert back.memory.nbytes() == bank.memory.rows.nbytes + bank.memory.offsets.nbytes + per_row
    assert back.bytes_per_place()["memory"] == back.memory.nbytes() / 3  # what `info` reports
    parts = info(tmp_path / "bank")["memory_bytes_per_place"]  # and split by part
    assert parts["novelty"] == bank.memory.novelty.nbytes / 3 > 0
    assert parts["near"] == bank.memory.near.nbytes / 3 > 0
    assert parts["rows"] == (bank.memory.rows.nbytes + bank.memory.offsets.nbytes) / 3
    assert sum(parts.values()) == pytest.approx(back.bytes_per_place()["memory"])
    x, mask, sel = _queries(np.random.default_rng(8))
    for how in ("none", "lof"):
        np.testing.assert_array_equal(memory_scores(back.memory, x, mask, sel, normalise=how),
                                      memory_scores(bank.memory, x, mask, sel, normalise=how))  # fmt: skip
    # remove / append keep the extras with their rows
    kept = B.remove(back, [1])
    np.testing.assert_array_equal(kept.memory.novelty, bank.memory.take([0, 2]).novelty)


def test_an_older_memory_npz_scores_plain_and_refuses_normalise(tmp_path):
    """A memory.npz of rows and offsets only (written before the self-novelty) loads and scores
    with normalise=none as before; asked to normalise it is one BankError naming memory.npz."""
    from placechange_jax import bank as B
    from placechange_jax.predictors.memory import memory_scores

    bank = _memory_bank()
    root = tmp_path / "bank"
    B.save(root, bank, op="by hand")
    npz = root / "versions" / "0001" / "memory.npz"
    np.savez(npz, rows=bank.memory.rows, offsets=bank.memory.offsets)
    old = B.load(root).memory
    assert old.novelty is None and old.frame is None and old.keypoints is None
    x, mask, sel = _queries(np.random.default_rng(9))
    np.testing.assert_array_equal(memory_scores(old, x, mask, sel),
                                  memory_scores(bank.memory, x, mask, sel))  # fmt: skip
    for how in ("lof", "ratio", "diff"):
        with pytest.raises(BankError, match=r"memory\.npz .*retrain / rebuild the bank") as e:
            memory_scores(old, x, mask, sel, normalise=how)
        assert "\n" not in str(e.value)


def test_removing_every_place_is_one_bank_error_and_the_bank_is_unchanged(tmp_path):
    """Before: `placechange-bank remove` of every place died in orbax's save with "Cannot save
    arrays with zero size" (a 57-line traceback); now one BankError, no version written."""
    from placechange_jax import bank as B
    from placechange_jax.apps.bank import BankAppConfig, bank_op

    root = tmp_path / "bank"
    B.save(root, _memory_bank(), op="by hand")
    for ids in ([0, 1, 2], [2, 1, 0, 1]):
        with pytest.raises(BankError, match="a bank keeps at least one place") as e:
            bank_op(BankAppConfig(op="remove", bank=str(root), places=ids))
        assert "\n" not in str(e.value)
    with pytest.raises(BankError, match="a bank keeps at least one place"):
        B.remove(_carried(2, 0), [0, 1])  # an SVM bank: orbax could not save its empty params
    assert [v["version"] for v in B.versions(root)] == [1] and B.current_version(root) == 1
    assert B.load(root).n_places == 3
    assert bank_op(BankAppConfig(op="remove", bank=str(root), places=[0, 2]))["n_places"] == 1


def _garbage(path):
    path.write_bytes(b"\x93NUMPY garbage: not what save wrote" * 7)


def _without(key: str):
    """Rewrites a memory.npz without one of its arrays."""

    def damage(path):
        with np.load(path) as z:
            kept = {k: z[k] for k in z.files if k != key}
        with open(path, "wb") as f:
            np.savez(f, **kept)

    return damage


MEMORY_DAMAGE = {
    "near without its settings": _without("near_settings"),
    "deleted": lambda p: p.unlink(),
    "garbage": _garbage,
    "emptied": lambda p: p.write_bytes(b""),
    "truncated": lambda p: p.write_bytes(p.read_bytes()[: p.stat().st_size // 2]),
}


@pytest.mark.parametrize("case", sorted(MEMORY_DAMAGE))
def test_a_damaged_memory_file_is_one_bank_damaged_line(tmp_path, case):
    """Before: a deleted memory.npz said "neither an anomaly predictor nor a place memory"
    (no file, no way back) and a garbage one quoted numpy's advice to load it "unsafely using
    allow_pickle"; now one BankDamaged naming the file, the version and `restore`."""
    from placechange_jax import bank as B

    root = tmp_path / "bank"
    B.save(root, _memory_bank(), op="by hand")
    B.save(root, B.load(root), op="again", parent=1)
    file = root / "versions" / "0002" / "memory.npz"
    MEMORY_DAMAGE[case](file)
    with pytest.raises(B.BankDamaged) as e:
        B.load(root)
    line = str(e.value)
    assert "\n" not in line and f"{file}: damaged (" in line, line
    assert f"version 2 of the bank {root} cannot be read" in line, line
    assert f"placechange-bank restore bank={root} version=N" in line, line
    assert "pickle" not in line.lower() and "neither" not in line, line
    assert B.restore(root, 1) == 3 and B.load(root).memory.n_places == 3


def test_a_bank_written_before_parts_were_recorded_still_names_a_missing_memory(tmp_path):
    import json

    from placechange_jax import bank as B

    root = tmp_path / "bank"
    B.save(root, _memory_bank(), op="by hand")
    version = root / "versions" / "0001"
    manifest = json.loads((version / "manifest.json").read_text())
    del manifest["parts"]  # as an older bank's manifest
    (version / "manifest.json").write_text(json.dumps(manifest))
    assert B.load(root).memory is not None
    (version / "memory.npz").unlink()
    with pytest.raises(B.BankDamaged, match=r"memory\.npz: damaged \(missing"):
        B.load(root)


def test_scorer_entry_gives_an_older_bank_the_plain_distance():
    from placechange_jax.bank import scorer_entry
    from placechange_jax.config import AnomalyConfig

    old = scorer_entry({"anomaly": {"scorer": "memory", "k": 1}})
    assert old["normalise"] == "none" and old["gap"] == AnomalyConfig().gap
    assert scorer_entry({})["scorer"] == "svm"
    new = scorer_entry({"anomaly": {"scorer": "memory", "normalise": "ratio", "gap": 1}})
    assert (new["normalise"], new["gap"]) == ("ratio", 1)


def test_appending_memory_banks_keeps_each_rows_extras():
    from placechange_jax import bank as B

    a, b = _memory_bank(3), _memory_bank(2)
    b = b._replace(manifest={**b.manifest, "sources": [{"name": "other"}]})
    both = B.append(a, b)
    assert both.n_places == 5 and both.memory.n_places == 5
    for f in ("frame", "keypoints", "novelty", "reach", "near"):
        np.testing.assert_array_equal(
            getattr(both.memory, f),
            np.concatenate([getattr(a.memory, f), getattr(b.memory, f)]),
        )
    assert both.memory.near_frames == 4
    old = b._replace(memory=b.memory._replace(novelty=None, reach=None, gap=0, novelty_k=0))
    assert B.append(a, old).memory.novelty is None  # scores with normalise=none until rebuilt
    other = b._replace(memory=b.memory._replace(near_frames=2))  # measured on other frames
    joined = B.append(a, other).memory
    assert joined.near is None and joined.near_frames == 0  # the absence measures it again


def test_the_track_carries_its_frames_and_the_selection_its_reference(tmp_path):
    """The track stores each map pose's frame, which the pose prior hands on as the query's
    reference frame (what the head's absence reads); a bank saved without it loads and selects
    as before, with no reference (-1)."""
    from placechange_jax import bank as B
    from placechange_jax.ranking.select import pose_places

    bank = _memory_bank()
    bank = bank._replace(track=bank.track._replace(frame=np.arange(9, dtype=np.int64) + 100))
    B.save(tmp_path / "with", bank, op="by hand")
    back = B.load(tmp_path / "with")
    np.testing.assert_array_equal(back.track.frame, bank.track.frame)
    xy = bank.track.xy[[4, 7]] + 1e-3
    sel = pose_places(back, xy, "frame")
    assert sel.frame.tolist() == [104, 107] and sel.place.tolist() == [1, 2]
    assert pose_places(back, xy, "keyframe").frame.tolist() == np.asarray(
        bank.places.frames)[pose_places(back, xy, "keyframe").place, 1].tolist()  # fmt: skip
    assert (pose_places(back, xy, "mean").frame == -1).all()
    kept = B.remove(back, [0])  # the frames follow their poses
    np.testing.assert_array_equal(kept.track.frame, bank.track.frame[3:])
    assert B.append(kept, B.take(back, [0])).track.frame.tolist() == [
        *range(103, 109),
        100,
        101,
        102,
    ]
    B.save(tmp_path / "without", bank._replace(track=bank.track._replace(frame=None)), op="by hand")
    old = B.load(tmp_path / "without")
    assert old.track.frame is None and (pose_places(old, xy, "frame").frame == -1).all()
