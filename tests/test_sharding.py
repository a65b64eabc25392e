"""The place axis sharded over devices (ops/shard.py), jax.distributed, the Hydra launchers.

The several-device checks run in one subprocess with four forced CPU devices
(``XLA_FLAGS=--xla_force_host_platform_device_count=4``): it writes the one-device and the
sharded results to an ``.npz`` and the tests here compare them.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import numpy as np
import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from placechange_jax import pipeline
from placechange_jax.apps.main import CONF_DIR
from placechange_jax.config import ComputeConfig, Config, ConfigError, register_configs, validate
from placechange_jax.ops import svm
from placechange_jax.predictors import families
from placechange_jax.predictors.train import train_bank, train_bank_sharded
from placechange_jax.runtime import shard

register_configs()

FOUR_DEVICES = textwrap.dedent(
    """
    import json, sys
    import jax, numpy as np
    from placechange_jax.ops.select import score_selected_jit as _score
    from placechange_jax.ops import svm
    from placechange_jax.runtime import shard
    from placechange_jax.predictors import families
    from placechange_jax.predictors.train import train_bank, train_bank_sharded
    from placechange_jax.runtime.spread import slice_args

    def problem(p, n=300, d=16, seed=0):
        rng = np.random.default_rng(seed)
        x = rng.standard_normal((p, n, d)).astype(np.float32)
        y = np.where(x[..., 0] + 0.5 * rng.standard_normal((p, n)) > 0, 1.0, -1.0)
        mask = rng.random((p, n)) < 0.9
        mask[3] = False  # an empty place: untrained in both
        return x, y.astype(np.float32), mask

    out, info = {}, {"devices": jax.device_count(), "auto": shard.use_sharding("auto")}
    for p in (32, 30):  # 30: padded to 32 with empty places, dropped after
        x, y, mask = problem(p)
        one = svm.train_svm_bank(x, y, mask, 1.0)
        many = shard.shard_places(svm.train_svm_bank, slice_args(x, y, mask, 1.0), p)
        for k in ("w", "b", "trained"):
            out[f"svm{p}_one_{k}"] = np.asarray(getattr(one, k))
            out[f"svm{p}_many_{k}"] = np.asarray(getattr(many, k))
        info[f"svm{p}_devices"] = len(many.w.sharding.device_set)
        info[f"svm{p}_shards"] = [s.data.shape[0] for s in many.w.addressable_shards]
    x, y, mask = problem(32, n=100, d=8, seed=1)
    key = jax.random.key(3)
    net = families.mlp(hidden=4)
    for name, fam, kw in (("lin", families.linear_svm(), {}), ("mlp", net, {"steps": 20})):
        one = train_bank(fam, x, y, mask, 1.0, key, **kw)
        many = train_bank_sharded(fam, x, y, mask, 1.0, key, **kw)
        for i, (a, b) in enumerate(zip(jax.tree.leaves(one.params), jax.tree.leaves(many.params))):
            out[f"{name}_one_{i}"], out[f"{name}_many_{i}"] = np.asarray(a), np.asarray(b)
        out[f"{name}_one_obj"], out[f"{name}_many_obj"] = one.objective, many.objective
        info[f"{name}_devices"] = len(jax.tree.leaves(many.params)[0].sharding.device_set)
    # What each device computes: one train_bank call per 8-place slice, under the bank's indices.
    for k in range(4):
        s = slice(8 * k, 8 * k + 8)
        part = train_bank(net, x[s], y[s], mask[s], 1.0, key, steps=20, place_index=np.arange(32)[s])
        for i, leaf in enumerate(jax.tree.leaves(part.params)):
            out[f"mlpslices_one_{i}"] = np.concatenate([out.get(f"mlpslices_one_{i}", leaf[:0]), leaf])
    fit = svm.train_svm_bank(*problem(30)[:3], 1.0)
    params = svm.SVMParams(fit.w, fit.b)
    rng = np.random.default_rng(2)
    q = rng.standard_normal((10, 50, 16)).astype(np.float32)  # 10 queries: padded to 12
    place = rng.integers(0, 30, 10)
    lin = families.linear_svm()
    out["score_one"] = np.asarray(_score(lin.apply, params, q, place))
    scored = shard.score_sharded(lin.apply, params, q, place)
    out["score_many"] = np.asarray(scored)
    q12, place12 = np.concatenate([q, q[:2]]), np.concatenate([place, place[:2]])
    scored12 = shard.score_sharded(lin.apply, params, q12, place12)
    info["score_shards"] = [s.data.shape[0] for s in scored12.addressable_shards]
    from placechange_jax.predictors.memory import build_memory
    rng = np.random.default_rng(4)  # 30 places of 4 frames of 8..39 rows: a coreset of 0.3
    counts = rng.integers(8, 40, size=120)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    desc = rng.integers(0, 255, size=(offsets[-1], 16), dtype=np.uint8)
    of_frame = np.arange(120) // 4
    for way, on in (("one", False), ("many", True)):
        mem = build_memory(desc, offsets, of_frame, 30, coreset=0.3, shard=on)
        out[f"coreset_{way}_rows"], out[f"coreset_{way}_offsets"] = mem.rows, mem.offsets
    info["coreset_map_rows"] = int(offsets[-1])
    np.savez(sys.argv[1], **out)
    print(json.dumps(info))
    """
)


@pytest.fixture(scope="module")
def four_devices(tmp_path_factory):
    """Runs :data:`FOUR_DEVICES` on four CPU devices; returns (arrays, info)."""
    path = tmp_path_factory.mktemp("shard") / "out.npz"
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4",
               JAX_PLATFORMS="cpu")  # fmt: skip
    run = subprocess.run(
        [sys.executable, "-c", FOUR_DEVICES, str(path)],
        env=env, capture_output=True, text=True, timeout=600,
        cwd=Path(__file__).resolve().parents[1],
    )  # fmt: skip
    assert run.returncode == 0, run.stderr[-4000:]
    return dict(np.load(path)), json.loads(run.stdout.strip().splitlines()[-1])


@pytest.mark.slow  # one subprocess on four forced CPU devices (~1 min)
def test_four_devices_are_seen_and_auto_shards(four_devices):
    _, info = four_devices
    assert info["devices"] == 4 and info["auto"] is True


@pytest.mark.slow  # one subprocess on four forced CPU devices (~1 min)
@pytest.mark.parametrize("p", [32, 30])
def test_sharded_svm_bank_equals_one_device_bank_exactly(four_devices, p):
    # Bit for bit: each device solves its 8 places as one block (one device: 16-place blocks),
    # and a place's result depends only on its own data and the shared key (the same coordinate
    # permutations); a place's arithmetic is elementwise across the block, so the block size
    # does not change its rounding.
    out, _ = four_devices
    for k in ("w", "b", "trained"):
        np.testing.assert_array_equal(out[f"svm{p}_many_{k}"], out[f"svm{p}_one_{k}"], err_msg=k)
    assert not out[f"svm{p}_many_trained"][3] and out[f"svm{p}_many_trained"].sum() == p - 1


@pytest.mark.slow  # one subprocess on four forced CPU devices (~1 min)
def test_sharded_svm_bank_is_spread_over_the_devices(four_devices):
    _, info = four_devices
    assert info["svm32_devices"] == 4
    assert info["svm32_shards"] == [8, 8, 8, 8]  # each device holds P/4 places


def _assert_leaves_close(out, one, many, **tol):
    leaves = sorted(k for k in out if k.startswith(f"{one}_one_"))
    assert leaves
    for k in leaves:
        np.testing.assert_allclose(out[k.replace(f"{one}_one_", f"{many}_many_")], out[k],
                                   err_msg=k, **tol)  # fmt: skip


@pytest.mark.slow  # one subprocess on four forced CPU devices (~1 min)
def test_sharded_linear_family_bank_equals_train_bank(four_devices):
    out, info = four_devices
    _assert_leaves_close(out, "lin", "lin", rtol=1e-6, atol=1e-7)
    assert info["lin_devices"] == 4


@pytest.mark.slow  # one subprocess on four forced CPU devices (~1 min)
def test_sharded_mlp_bank_equals_its_slices_trained_alone(four_devices):
    # The generic optax loop is not bit-stable across batch sizes: a 32-place vmap and an 8-place
    # one round differently, and Adam on the non-smooth hinge (keeping the best step seen) can
    # turn that into a different step for a place. So each device's share is compared with
    # train_bank on the same 8 places (same indices, same key), and the whole bank's objective
    # with the one-device bank's, loosely.
    out, info = four_devices
    _assert_leaves_close(out, "mlpslices", "mlp", rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(out["mlp_many_obj"], out["mlp_one_obj"], rtol=0.05)
    assert info["mlp_devices"] == 4


@pytest.mark.slow  # one subprocess on four forced CPU devices (~1 min)
def test_sharded_scores_equal_one_device_scores(four_devices):
    out, info = four_devices
    np.testing.assert_allclose(out["score_many"], out["score_one"], rtol=1e-6, atol=1e-6)
    assert info["score_shards"] == [3, 3, 3, 3]  # 12 queries over 4 devices


@pytest.mark.slow  # one subprocess on four forced CPU devices (~1 min)
def test_sharded_coreset_keeps_the_rows_of_one_device(four_devices):
    out, info = four_devices
    for k in ("rows", "offsets"):
        np.testing.assert_array_equal(out[f"coreset_many_{k}"], out[f"coreset_one_{k}"])
    assert 0 < len(out["coreset_one_rows"]) < 0.5 * info["coreset_map_rows"]  # a real coreset


# ------------------------------------------------------------------ one device (in process)


def test_use_sharding_modes():
    assert shard.use_sharding("auto", n_devices=1) is False
    assert shard.use_sharding("auto", n_devices=2) is True
    assert shard.use_sharding("on", n_devices=1) is True
    assert shard.use_sharding("off", n_devices=8) is False
    with pytest.raises(ValueError, match="compute.shard='yes'"):
        shard.use_sharding("yes")


def test_pad_places_adds_empty_places_the_svm_leaves_untrained():
    x = np.ones((5, 4, 3), np.float32)
    y, mask = np.ones((5, 4), np.float32), np.ones((5, 4), bool)
    px, py, pm = shard.pad_places((x, y, mask), 4)
    assert px.shape == (8, 4, 3) and not pm[5:].any() and (px[5:] == 0).all()
    assert shard.pad_places(x, 5) is x  # already a multiple: untouched
    fit, info = svm.train_svm_bank(px, py, pm, np.zeros(8), return_info=True)
    assert not np.asarray(fit.trained[5:]).any()
    assert (np.asarray(fit.w[5:]) == 0).all() and (np.asarray(info.epochs[5:]) == 0).all()


@pytest.mark.slow
def test_one_device_mesh_gives_the_unsharded_bank_bit_for_bit():
    rng = np.random.default_rng(4)
    x = rng.standard_normal((6, 60, 5)).astype(np.float32)
    y = np.where(x[..., 1] > 0, 1.0, -1.0).astype(np.float32)
    key = jax.random.key(0)
    mesh = shard.place_mesh(jax.devices()[:1])
    one = train_bank(families.linear_svm(), x, y, None, 1.0, key)
    many = train_bank_sharded(families.linear_svm(), x, y, None, 1.0, key, mesh=mesh)
    for a, b in zip(jax.tree.leaves(one), jax.tree.leaves(many), strict=True):
        np.testing.assert_array_equal(np.asarray(b), np.asarray(a))


# ------------------------------------------------------------------ config and jax.distributed


def _compose(overrides: list[str], hydra: bool = False):
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        return compose(config_name="config", overrides=overrides, return_hydra_config=hydra)


def test_compute_group_composes_with_defaults():
    cfg = OmegaConf.to_object(_compose([]))
    assert cfg.compute == ComputeConfig()  # shard=auto, distributed off
    cfg = OmegaConf.to_object(_compose([
        "compute.shard=on", "compute.distributed=true", "compute.coordinator_address=node0:1234",
        "compute.num_processes=2", "compute.process_id=1",
    ]))  # fmt: skip
    assert validate(cfg).compute.process_id == 1 and cfg.compute.shard == "on"


@pytest.mark.parametrize(
    "changes, setting",
    [
        ({"shard": "always"}, "compute.shard"),
        ({"num_processes": 0}, "compute.num_processes"),
        ({"num_processes": 2, "process_id": 2}, "compute.process_id"),
        ({"process_id": -1}, "compute.process_id"),
        ({"coordinator_address": "node0"}, "compute.coordinator_address"),
        ({"coordinator_address": "node0:http"}, "compute.coordinator_address"),
    ],
)
def test_bad_compute_settings_name_the_setting(changes, setting):
    cfg = Config(compute=ComputeConfig(**changes))
    with pytest.raises(ConfigError, match=setting):
        validate(cfg)


def _forbid(*args, **kwargs):
    raise AssertionError("jax.distributed.initialize must not be called")


def test_distributed_false_never_initializes(monkeypatch):
    monkeypatch.setattr(jax.distributed, "initialize", _forbid)
    assert shard.initialize_distributed(ComputeConfig()) is False


def test_distributed_true_passes_the_settings(monkeypatch):
    calls = []
    monkeypatch.setattr(jax.distributed, "is_initialized", lambda: False)
    monkeypatch.setattr(jax.distributed, "initialize", lambda **kw: calls.append(kw))
    compute = ComputeConfig(distributed=True, coordinator_address="n0:99", num_processes=2,
                            process_id=0)  # fmt: skip
    assert shard.initialize_distributed(compute) is True
    assert calls == [{"coordinator_address": "n0:99", "num_processes": 2, "process_id": 0}]


def test_distributed_failure_names_the_settings(monkeypatch):
    def refuse(**kw):
        raise ValueError("coordinator_address should be defined")

    monkeypatch.setattr(jax.distributed, "is_initialized", lambda: False)
    monkeypatch.setattr(jax.distributed, "initialize", refuse)
    with pytest.raises(shard.DistributedError, match="compute.coordinator_address=None"):
        shard.initialize_distributed(ComputeConfig(distributed=True))


class _Stop(Exception):
    pass


def _stop(*args, **kwargs):
    raise _Stop


@pytest.mark.parametrize("distributed", [False, True])
def test_pipeline_run_initializes_distributed_first_and_only_when_asked(
    monkeypatch, tmp_path, distributed
):
    calls = []
    monkeypatch.setattr(jax.distributed, "is_initialized", lambda: False)
    monkeypatch.setattr(jax.distributed, "initialize", lambda **kw: calls.append(kw))
    monkeypatch.setattr(pipeline, "load_inputs", _stop)  # the first stage: stop the run there
    cfg = Config(compute=ComputeConfig(distributed=distributed), output_dir=str(tmp_path))
    with pytest.raises(_Stop):
        pipeline.run(cfg)
    assert len(calls) == int(distributed)


# ------------------------------------------------------------------ Hydra launchers


def test_local_joblib_launcher_config_composes():
    pytest.importorskip("hydra_plugins.hydra_joblib_launcher")
    launcher = _compose(["hydra/launcher=local", "hydra.launcher.n_jobs=3"], hydra=True)
    launcher = launcher.hydra.launcher
    assert launcher._target_.endswith("JoblibLauncher") and launcher.n_jobs == 3


def test_slurm_launcher_config_composes():
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    cfg = _compose(["hydra/launcher=slurm", "hydra.launcher.partition=gpu"], hydra=True)
    launcher = cfg.hydra.launcher
    assert launcher._target_.endswith("SlurmLauncher") and launcher.partition == "gpu"
    assert (launcher.timeout_min, launcher.gpus_per_node, launcher.mem_gb) == (60, 1, 32)
    assert launcher.cpus_per_task == 8


@pytest.mark.slow
def test_one_cpu_device_per_core_before_jax_starts():
    """The benchmarks set one CPU device per core before JAX starts
    (``runtime.shard.one_cpu_device_per_core``), so ``compute.shard=auto`` spreads the banks over
    the cores; a count the user set is kept."""
    code = textwrap.dedent(
        """
        import os, jax
        from placechange_jax.runtime.shard import one_cpu_device_per_core
        print(one_cpu_device_per_core(), jax.device_count(), len(os.sched_getaffinity(0)))
        """
    )
    env = {k: v for k, v in os.environ.items() if k not in ("JAX_NUM_CPU_DEVICES", "XLA_FLAGS")}
    env["JAX_PLATFORMS"] = "cpu"
    run = lambda e: subprocess.run(
        [sys.executable, "-c", code], env=e, capture_output=True, text=True, check=True
    ).stdout.split()
    set_to, devices, cores = run(env)
    assert set_to == cores == devices
    kept = run({**env, "JAX_NUM_CPU_DEVICES": "3"})
    assert kept[:2] == ["None", "3"]
