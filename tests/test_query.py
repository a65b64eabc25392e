"""placechange-query on the tiny city: the bank alone reproduces the pipeline's ranking."""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from placechange_jax import bank as B
from placechange_jax import pipeline as P
from placechange_jax.apps.hydra_app import paper_config
from placechange_jax.apps.query import QueryConfig, query
from placechange_jax.config import Config, ConfigError, replace

REPO = Path(__file__).resolve().parents[1]


def _cfg(root: Path, out: Path, **changes) -> Config:
    base = {"dataset.size": "tiny", "paths.root": str(root), "paths.data_dir": str(root / "data"),
            "paths.cache_dir": str(root / "features"), "features.workers": 1,
            "features.progress": False, "upd.places_per_frame": 0.1,
            "experiment.figures": False, "output_dir": str(out)}  # fmt: skip
    return paper_config(**{**base, **changes})  # appearance places: keyframe grids from LCF


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """The pipeline's stages on the tiny city; then the map and its features are moved away."""
    home = tmp_path_factory.mktemp("qhome")
    cfg = _cfg(home, home / "run", **{"anomaly.scorer": "svm"})  # the anomaly predictor
    inputs, feats, places, banks = P.train_stages(cfg)
    family = P.make_family(cfg.classifier)
    stage = P.run_queries(cfg, family, inputs, feats, places, banks)
    P.write_outputs(cfg, home / "run", inputs, places, banks, stage)
    # ... and a memory bank (a k-centre coreset of half of each place's features, 3 neighbours,
    # the places around it, the learned metric; ranked by the soft nuisance rule, each query's
    # head re-ordered by its support and the rest blended with their neighbours), whose queries
    # must read nothing of the map either
    mcfg = replace(cfg, **{"anomaly.scorer": "memory", "anomaly.coreset": 0.5, "anomaly.k": 3,
                           "anomaly.scope": "neighbours", "anomaly.projection": "learned",
                           "anomaly.projection_steps": 50, "nuisance.drop": "soft",
                           "head.size": 10, "head.rest_weight": 0.25,
                           # every query reads what it no longer shows of its reference frame
                           "head.absent_weight": 1.0, "head.absent_gate": float("inf"),
                           "output_dir": str(home / "mrun")})  # fmt: skip
    mbanks = P.Banks(None, banks.nuisance, P.build_place_memory(mcfg, inputs, feats, places))
    mstage = P.run_queries(mcfg, family, inputs, feats, places, mbanks)
    assert mstage.absent_queries == len(mstage.batch.frames)  # the gate open: every query
    P.write_outputs(mcfg, home / "mrun", inputs, places, mbanks, mstage)
    images = home / "images"  # the query images, copied out of the map
    images.mkdir()
    paths = []
    for q in stage.batch.frames:
        paths.append(images / f"{int(q):04d}.png")
        shutil.copy(inputs.seq.path(int(q)), paths[-1])
    xy_ref = np.asarray(inputs.seq.xy)[stage.batch.refs]
    shutil.move(home / "data", home / "data-gone")
    shutil.move(home / "features", home / "features-gone")
    return {"home": home, "bank": home / "run" / "bank", "stage": stage, "paths": paths,
            "xy_ref": xy_ref, "memory_bank": home / "mrun" / "bank", "memory_stage": mstage,
            "memory": mbanks.memory}  # fmt: skip


@pytest.mark.parametrize("which", ["svm", "memory"])
def test_query_equals_the_pipeline_given_positions(trained, tmp_path, which):
    st = trained["stage" if which == "svm" else "memory_stage"]
    bank = trained["bank" if which == "svm" else "memory_bank"]
    cfg = QueryConfig(bank=str(bank), images=[str(p) for p in trained["paths"]],
                      positions=trained["xy_ref"].tolist(), output_dir=str(tmp_path),
                      progress=False)  # fmt: skip
    r = query(cfg)
    np.testing.assert_array_equal(r["selection"].place, st.batch.place)
    s = r["scores"]
    for i in range(len(trained["paths"])):
        n = int(st.batch.mask[i].sum())
        assert int(s["mask"][i].sum()) == n
        np.testing.assert_allclose(s["anomaly"][i, :n], np.asarray(st.anomaly)[i, :n], rtol=1e-5,
                                   atol=1e-6)  # fmt: skip
        np.testing.assert_allclose(s["nuisance"][i, :n], np.asarray(st.nuisance)[i, :n],
                                   rtol=1e-5, atol=1e-6)  # fmt: skip
        np.testing.assert_array_equal(s["keep"][i, :n], st.result["keep"][i, :n])
        # what the survivors are ranked by, the head's re-ordering included (the bank's head)
        np.testing.assert_allclose(s["score"][i, :n], st.result["score"][i, :n], rtol=1e-4,
                                   atol=1e-5)  # fmt: skip
        # the pipeline's rank = the first survivor inside a change, by the query's own ranks; a
        # miss ranks every feature + 1
        inside = st.batch.inside[i, :n] & s["keep"][i, :n]
        rank = s["rank"][i, :n][inside].min() if inside.any() else n + 1
        assert rank == st.result["rank"][i]
    if which == "memory":  # a real memory: fewer rows than the map, every place has some
        mem = B.load(bank).memory
        assert B.load(bank).anomaly is None and mem.n_places == B.load(bank).n_places
        assert 0 < mem.sizes().min() and mem.rows.dtype == np.uint8
        built = trained["memory"].projection
        assert mem.projection is not None and set(mem.projection) == set(built)
        for k, v in built.items():  # the learned metric round-trips through the bank
            np.testing.assert_array_equal(mem.projection[k], v)
        assert s["keep"][s["mask"]].all()  # the soft rule drops nothing
        return
    with open(tmp_path / "changes.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == int(st.batch.mask.sum())
    assert set(rows[0]) == {"image", "place", "rank", "x", "y", "size", "anomaly_score",
                            "nuisance_score", "kept"}  # fmt: skip
    first = [r for r in rows if r["image"] == str(trained["paths"][0])]
    ranks = [int(r["rank"]) for r in first if r["kept"] == "1"]
    assert ranks == list(range(1, len(ranks) + 1))
    assert len(list(tmp_path.glob("*.png"))) == len(trained["paths"])


def test_the_blend_past_the_head_is_the_banks_and_can_be_turned_off(trained, tmp_path):
    """The memory bank records the run's blend past the head; ``rest_weight=0`` turns it off
    for a query: the head is the same, the ranking past it is the rule's."""
    bank = trained["memory_bank"]
    assert B.load(bank).manifest["head"]["rest_weight"] == 0.25  # the memory run's
    run = dict(bank=str(bank), images=[str(p) for p in trained["paths"]], figures=False,
               positions=trained["xy_ref"].tolist(), progress=False)  # fmt: skip
    blended = query(QueryConfig(**run, output_dir=str(tmp_path / "a")))["scores"]
    off = query(QueryConfig(**run, rest_weight=0.0, output_dir=str(tmp_path / "b")))["scores"]
    head = (off["rank"] >= 1) & (off["rank"] <= 10)
    np.testing.assert_array_equal(blended["rank"][head], off["rank"][head])
    assert (blended["rank"][~head] != off["rank"][~head]).any()


def test_the_heads_length_where_it_reads_the_absence_is_the_banks_and_overridable(
    trained, tmp_path
):
    """The memory bank records ``head.absent_size`` (0: the head's own 10); ``absent_size=25``
    lengthens the head of every query that reads the absence (here all: the gate is open)."""
    bank = trained["memory_bank"]
    assert B.load(bank).manifest["head"]["absent_size"] == 0
    run = dict(bank=str(bank), images=[str(p) for p in trained["paths"]], figures=False,
               positions=trained["xy_ref"].tolist(), progress=False)  # fmt: skip
    plain = query(QueryConfig(**run, output_dir=str(tmp_path / "a")))["scores"]
    longer = query(QueryConfig(**run, absent_size=25, output_dir=str(tmp_path / "b")))["scores"]
    np.testing.assert_array_equal(longer["rank"] > 0, plain["rank"] > 0)  # the same survivors
    assert (longer["rank"] != plain["rank"]).any()  # in another order (test_absent: which)


def test_nbnn_fallback_finds_the_pose_priors_place(trained, tmp_path):
    st = trained["stage"]
    r = query(QueryConfig(bank=str(trained["bank"]), images=str(trained["home"] / "images"),
                          output_dir=str(tmp_path), figures=False, progress=False))  # fmt: skip
    assert r["selection"].how == "keyframe-nbnn"
    place = r["selection"].place
    agree = float(np.mean(place == st.batch.place))
    # The map holds both laps, so a query's own (second-lap) place is in the bank too: a choice
    # is "the same spot" when the chosen place has a map pose within 10 m of the reference's.
    track = B.load(trained["bank"]).track
    near = [np.linalg.norm(track.xy[track.place == p] - xy, axis=1).min() <= 10.0
            for p, xy in zip(place, trained["xy_ref"], strict=True)]  # fmt: skip
    print(f"nbnn: same place {agree:.3f}, same spot {np.mean(near):.3f}")
    # measured on the tiny city: 5 of 13 the pose prior's place, 8 of 13 the same spot
    assert agree >= 0.3 and np.mean(near) >= 0.5, (agree, np.mean(near))


def test_bank_refuses_another_extractor(trained, tmp_path):
    bank = B.load(trained["bank"])
    m = json.loads(json.dumps(bank.manifest))
    m["extractor"]["sift"]["config"]["contrast_threshold"] = 0.02
    B.save(tmp_path / "bank", bank._replace(manifest=m), op="edited")
    with pytest.raises(B.BankError, match=r"made with 'opencv-sift.*contrast=0.04.*contrast=0.02"):
        query(QueryConfig(bank=str(tmp_path / "bank"), images=[str(trained["paths"][0])],
                          positions=[[0.0, 0.0]], output_dir=str(tmp_path / "q")))  # fmt: skip


def test_interrupted_save_keeps_the_last_good_version(trained, tmp_path, monkeypatch):
    root = tmp_path / "bank"
    shutil.copytree(trained["bank"], root)
    bank = B.load(root)
    real = B.save_bank

    def dies(path, cb):
        if Path(path).name == "nuisance":
            raise KeyboardInterrupt("killed mid-write")
        return real(path, cb)

    monkeypatch.setattr(B.store, "save_bank", dies)  # the store's own writer of each predictor
    with pytest.raises(KeyboardInterrupt):
        B.save(root, B.remove(bank, [0]), op="remove [0]")
    assert B.current_version(root) == 1 and B.load(root).n_places == bank.n_places
    assert [v["version"] for v in B.versions(root)] == [1]  # no half version is offered
    monkeypatch.setattr(B.store, "save_bank", real)
    assert B.save(root, B.remove(bank, [0]), op="remove [0]") == 2
    assert not list((root / "versions").glob("*.tmp"))
    assert B.load(root).n_places == bank.n_places - 1


def test_bad_input_fails_clearly(trained, tmp_path):
    bank, img = str(trained["bank"]), str(trained["paths"][0])
    with pytest.raises(ConfigError, match="nope.png"):
        query(QueryConfig(bank=bank, images=[str(tmp_path / "nope.png")]))
    broken = tmp_path / "broken.png"
    broken.write_bytes(b"not an image")
    with pytest.raises(ConfigError, match="broken.png"):
        query(QueryConfig(bank=bank, images=[str(broken)], positions=[[0, 0]],
                          output_dir=str(tmp_path)))  # fmt: skip
    with pytest.raises(ConfigError, match="2 positions for 1 images"):
        query(QueryConfig(bank=bank, images=[img], positions=[[0, 0], [1, 1]]))
    with pytest.raises(B.BankError, match="not a bank directory"):
        query(QueryConfig(bank=str(tmp_path), images=[img]))


def test_placechange_query_command(trained, tmp_path):
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    cmd = [sys.executable, "-m", "placechange_jax.apps.query", f"bank={trained['bank']}",
           f"images={trained['home'] / 'images'}", "top_k=5", "progress=false",
           f"hydra.run.dir={tmp_path}"]  # fmt: skip
    done = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    out = json.loads((tmp_path / "query.json").read_text())
    assert len(out["images"]) == len(trained["paths"]) and (tmp_path / "changes.csv").is_file()
    from test_page import parse_page

    page = parse_page(tmp_path / "index.html")  # over the PNGs: every one it names exists
    assert len(page.rows) == len(out["images"])
    assert sorted(r for r in page.refs if r.endswith(".png")) == sorted(
        2 * [r["png"] for r in out["images"]]  # the image and its link
    )
    assert [int(r["data-place"]) for r in page.rows] == [r["place"] for r in out["images"]]
