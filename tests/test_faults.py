"""SIGKILL mid-stage: extraction, bank training and a bank save, each killed, then rerun.

A child process runs the stage on the tiny city and kills itself (``SIGKILL``, no exception,
no cleanup) at a seeded random point: at the k-th write (a file opened for writing, a rename,
a mkdir or a removal under the stage's folder, seen by an audit hook) or, for training, which
writes little (the match links), after a seeded delay inside the measured training time. Then: whatever the
kill left is never read as complete (a cache entry or a bank version either loads whole and
equal to the uninterrupted one, or is not offered), the rerun resumes (extraction keeps its
finished chunks) and its result is bit-identical to an uninterrupted run.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from placechange_jax import bank as B
from placechange_jax import pipeline as P
from placechange_jax.apps.hydra_app import paper_config
from placechange_jax.features import extract as X
from placechange_jax.features import store

REPO = Path(__file__).resolve().parents[1]
VARIABLE = (
    "seconds",
    "peak_rss_mib",
    "output_dir",
    "provenance",
)  # what may differ between two equal runs

# SIGKILLed subprocesses of tiny-city stages: run by .ci/run with the slow tests.
pytestmark = pytest.mark.slow

# The child: runs one stage; an audit hook counts writes under spec["under"] and SIGKILLs the
# process at the k-th; without k it runs to the end and records the writes it saw.
CHILD = r"""
import json, os, signal, sys, threading
spec = json.loads(sys.argv[1])
seen = []

def _path(a):
    try:
        return os.fsdecode(a)
    except TypeError:  # a file descriptor
        return ""

def hook(event, args):
    if event == "open":
        writing = bool(args[2] & (os.O_WRONLY | os.O_RDWR))
    elif event in ("os.rename", "os.remove", "os.mkdir", "os.rmdir", "shutil.rmtree"):
        writing = True
    else:
        return
    path = _path(args[0])
    if not writing or not (path + os.sep).startswith(spec["under"] + os.sep):
        return
    rel = os.path.relpath(path, spec["under"]).replace(str(os.getpid()), "PID")
    seen.append(f"{event} {rel}")
    if len(seen) == spec.get("k"):
        where = f"write {len(seen)}: {seen[-1]}"
        if spec.get("after"):  # a moment later: inside the write, or wherever it has got to
            threading.Timer(spec["after"], kill, (f"{spec['after']:.4f} s after {where}",)).start()
        else:
            kill(f"at {where}")

def kill(where):
    print(f"killed {where}", file=sys.stderr, flush=True)
    os.kill(os.getpid(), signal.SIGKILL)

sys.addaudithook(hook)
from placechange_jax.apps.hydra_app import paper_config

cfg = paper_config(**spec["cfg"])  # the paper's: LCF and the experience are extracted too
if spec["stage"] == "extract":  # what pipeline.extract_features does, without importing JAX
    from placechange_jax.data import load_dataset
    from placechange_jax.features.extract import extract_lcf, extract_sift
    seq, experience = load_dataset(cfg.dataset, cfg.paths)
    for s in (seq, experience):
        extract_sift(s, cfg.features, cfg.paths.cache_dir)
    extract_lcf(seq, cfg.features, cfg.paths.cache_dir)
elif spec["stage"] == "train":
    from placechange_jax import pipeline as P
    real_n, real_a = P.train_nuisance_bank, P.train_anomaly_bank
    def nuisance(*a, **kw):
        threading.Timer(spec["delay"], kill, (f"after {spec['delay']:.2f} s of training",)).start()
        return real_n(*a, **kw)
    def anomaly(*a, **kw):
        real_a(*a, **kw)
        kill("at the end of training (the delay outlasted it)")
    P.train_nuisance_bank, P.train_anomaly_bank = nuisance, anomaly
    P.run(cfg)
elif spec["stage"] == "save":
    from placechange_jax import bank as B
    bank = B.load(spec["src"])
    if spec["remove"]:
        bank = B.remove(bank, [0])
    B.save(spec["root"], bank, op="fault test", parent=spec["parent"])
with open(spec["record"], "w") as f:
    json.dump(seen, f)
"""


def _cfg(home: Path, cache: Path, out: Path) -> dict:
    return {"dataset.size": "tiny", "paths.root": str(home), "paths.data_dir": str(home / "data"),
            "paths.cache_dir": str(cache), "features.workers": 1, "features.progress": False,
            "features.chunk_size": 8, "upd.places_per_frame": 0.1, "experiment.figures": False,
            "output_dir": str(out)}  # fmt: skip


def _child(spec: dict, home: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONDONTWRITEBYTECODE": "1",
           "PLACECHANGE_HOME": str(home)}  # fmt: skip
    cmd = [sys.executable, "-c", CHILD, json.dumps(spec)]
    return subprocess.run(cmd, env=env, cwd=REPO, capture_output=True, text=True, timeout=300)


def _recorded(spec: dict, home: Path) -> list[str]:
    """Runs the child to the end; the writes it made under ``spec["under"]``."""
    done = _child(spec, home)
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(Path(spec["record"]).read_text())


def _killed(spec: dict, home: Path) -> str:
    """Runs the child with a kill point; asserts SIGKILL ended it; its last stderr line."""
    done = _child(spec, home)
    assert done.returncode == -signal.SIGKILL, (done.returncode, done.stderr[-3000:])
    assert not Path(spec["record"]).exists()  # it never reached its end
    return done.stderr.strip().splitlines()[-1]


@pytest.fixture(scope="module")
def city(tmp_path_factory):
    """The tiny city, its features extracted by an uninterrupted child (recording its writes,
    8-frame chunks) and an uninterrupted pipeline run on them: the references."""
    home = tmp_path_factory.mktemp("faults")
    cache = home / "features"
    spec = {"stage": "extract", "cfg": _cfg(home, cache, home / "ref"), "under": str(cache),
            "record": str(home / "extract-writes.json")}  # fmt: skip
    inputs = P.load_inputs(paper_config(**spec["cfg"]))  # generates the city once
    writes = _recorded(spec, home)
    summary = P.run(paper_config(**spec["cfg"]))
    return {"home": home, "cache": cache, "writes": writes, "summary": summary,
            "inputs": inputs}  # fmt: skip


def _entries(cache: Path) -> dict[str, dict[str, np.ndarray]]:
    """Every complete cache entry's arrays, by entry name."""
    out = {}
    for entry in sorted(p for p in cache.iterdir() if p.is_dir() and store.is_complete(p)):
        names = store.SIFT_ARRAYS if entry.name.startswith("sift") else store.LCF_ARRAYS
        out[entry.name] = {n: np.load(entry / f"{n}.npy") for n in names}
    return out


def _assert_same_arrays(a: dict, b: dict) -> None:
    for name in a:
        for k in a[name]:
            x, y = a[name][k], b[name][k]
            same = x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes()
            assert same, (name, k)


@pytest.mark.parametrize(("seed", "later"), [(0, False), (1, False), (2, True), (None, False)])
def test_killed_extraction_resumes_bit_identical(city, tmp_path, seed, later, monkeypatch):
    """Killed at the k-th write, or (``later``) a seeded few ms after it, mid-chunk or mid-write;
    seed None: just after an entry's meta.json, before its chunks are cleared."""
    writes, rng = city["writes"], np.random.default_rng(seed)
    k = int(rng.integers(1, len(writes) + 1))
    if seed is None:
        meta = next(i for i, w in enumerate(writes) if "/meta.json" in w)
        k = 1 + next(i for i in range(meta, len(writes)) if writes[i].startswith("shutil.rmtree "))
    after = float(rng.uniform(0.0, 0.05)) if later else 0.0
    cache = tmp_path / "features"
    spec = {"stage": "extract", "cfg": _cfg(city["home"], cache, tmp_path / "out"), "k": k,
            "after": after, "under": str(cache),
            "record": str(tmp_path / "writes.json")}  # fmt: skip
    last = _killed(spec, city["home"])
    print(last)
    assert last.endswith(f"write {k}: {writes[k - 1]}")
    reference = _entries(city["cache"])
    left = _entries(cache)  # a complete entry after the kill is whole and equal
    _assert_same_arrays(left, {n: reference[n] for n in left})
    chunks = {c.relative_to(cache).as_posix() for c in cache.glob("*/chunks/chunk_*.npz")}
    kept = {c for c in chunks if c.split("/")[0] not in left}  # finished before the kill

    computed = []
    real = X._run_chunk
    monkeypatch.setattr(X, "_run_chunk", lambda *t: computed.append(t[-1]) or real(*t))
    P.extract_features(paper_config(**spec["cfg"]), city["inputs"])
    computed = {Path(c).relative_to(cache).as_posix() for c in computed}
    todo = sum(-(-store.read_meta(city["cache"] / e)["n_frames"] // 8)
               for e in reference if e not in left)  # fmt: skip
    assert not kept & computed and len(computed) == todo - len(kept)  # resumed, nothing redone
    again = _entries(cache)
    assert again.keys() == reference.keys()
    _assert_same_arrays(again, reference)
    assert not list(cache.rglob("*.tmp"))
    assert not list(cache.glob("*/chunks"))  # merged and cleared, also where meta.json was in


def _bank_arrays(bank: B.Bank) -> dict[str, np.ndarray]:
    arrays = {}
    for name, cb in (("anomaly", bank.anomaly), ("nuisance", bank.nuisance)):
        if cb is None:
            continue
        leaves = jax.tree_util.tree_leaves_with_path(cb.params)
        arrays |= {f"{name}{jax.tree_util.keystr(k)}": np.asarray(v) for k, v in leaves}
        arrays[f"{name}.trained"] = np.asarray(cb.trained)
    arrays |= {f"places.{k}": v for k, v in bank.places._asdict().items()}
    arrays |= {f"track.{k}": v for k, v in bank.track._asdict().items()}
    return arrays


def _assert_same_bank(a: B.Bank, b: B.Bank) -> None:
    x, y = _bank_arrays(a), _bank_arrays(b)
    assert x.keys() == y.keys() and len(x) > 4
    for k in x:
        assert x[k].dtype == y[k].dtype and x[k].tobytes() == y[k].tobytes(), k
    assert _manifest(a) == _manifest(b)


def _manifest(bank: B.Bank) -> dict:
    """The manifest less what names this run (its history, output and cache folders)."""
    m = {k: v for k, v in bank.manifest.items() if k not in ("history", "n_places")}
    return {
        **m,
        "config": {k: v for k, v in m["config"].items() if k not in ("paths", "output_dir")},
    }


def test_killed_training_reruns_bit_identical(city, tmp_path):
    home, ref = city["home"], city["summary"]
    cache = tmp_path / "features"  # the features, not the match links: training writes those
    shutil.copytree(city["cache"], cache, ignore=shutil.ignore_patterns("links-*"))
    train_s = ref["seconds"]["nuisance"] + ref["seconds"]["anomaly"]
    delay = float(np.random.default_rng(2).uniform(0.05, 0.95) * train_s)
    out = tmp_path / "out"
    spec = {"stage": "train", "cfg": _cfg(home, cache, out), "delay": delay, "under": str(out),
            "record": str(tmp_path / "writes.json")}  # fmt: skip
    print(_killed(spec, home))
    with pytest.raises(B.BankError, match="not a bank directory|no such directory"):
        B.load(out / "bank")  # the run died before its bank: nothing half-written is offered
    for links in cache.glob("links-*.npy"):  # written before the kill: whole, as unkilled
        assert np.load(links).tobytes() == np.load(city["cache"] / links.name).tobytes()

    summary = P.run(paper_config(**spec["cfg"]))
    a, b = ({k: v for k, v in s.items() if k not in VARIABLE} for s in (summary, ref))
    assert json.dumps(a, sort_keys=True, default=str) == json.dumps(b, sort_keys=True, default=str)
    _assert_same_bank(B.load(out / "bank"), B.load(Path(ref["output_dir"]) / "bank"))


def _bank_root(src: Path, root: Path, first: bool) -> Path:
    """Where a save goes: an empty folder (a bank's first save) or a copy of ``src`` (its next)."""
    if not first:
        shutil.copytree(src, root)
    return root


def _save_spec(city: dict, root: Path, first: bool, record: Path) -> dict:
    src = Path(city["summary"]["output_dir"]) / "bank"
    return {"stage": "save", "cfg": {}, "src": str(src), "remove": not first,
            "parent": None if first else 1, "under": str(root), "root": str(root),
            "record": str(record)}  # fmt: skip


@pytest.fixture(scope="module")
def saved(city, tmp_path_factory):
    """Per scenario (first save or not): an unkilled child's save (the reference) and the
    writes it made."""
    out, src = {}, Path(city["summary"]["output_dir"]) / "bank"
    for first in (True, False):
        folder = tmp_path_factory.mktemp("saved")
        root = _bank_root(src, folder / "ref", first)
        writes = _recorded(_save_spec(city, root, first, folder / "writes.json"), city["home"])
        assert any("CURRENT" in w for w in writes) and any("anomaly" in w for w in writes)
        out[first] = (root, writes)
    return out


@pytest.mark.parametrize(("first", "seed"), [(True, 3), (True, None), (False, 4), (False, None)])
def test_killed_bank_save_keeps_the_last_good_version(city, saved, tmp_path, first, seed):
    """A kill while writing a version (at a seeded write; None: the last, CURRENT's rename):
    CURRENT stays on the last good version (a bank's first save: load is a clear BankError);
    the rerun writes the version an unkilled save does."""
    src = Path(city["summary"]["output_dir"]) / "bank"
    v1 = B.load(src)
    ref_root, writes = saved[first]
    k = len(writes) if seed is None else int(np.random.default_rng(seed).integers(1, len(writes)))
    root = _bank_root(src, tmp_path / "killed", first)
    spec = {**_save_spec(city, root, first, tmp_path / "writes.json"), "k": k}
    last = _killed(spec, city["home"])
    print(last)
    assert last.endswith(f"write {k}: {writes[k - 1]}")
    if first:
        with pytest.raises(B.BankError, match="not a bank directory|points at"):
            B.load(root)
    else:
        assert B.current_version(root) == 1
        _assert_same_bank(B.load(root), v1)
    for v in B.versions(root) if (root / "CURRENT").is_file() else []:
        B.load(root, v["version"])  # every version offered loads whole

    new = v1 if first else B.remove(B.load(root), [0])
    n = B.save(root, new, op="fault test", parent=None if first else 1)
    assert B.current_version(root) == n and not list((root / "versions").glob("*.tmp"))
    _assert_same_bank(B.load(root), B.load(ref_root))
