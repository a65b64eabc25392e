"""paths.compile_cache: JAX's persistent compilation cache, so a later run reuses compiled
programs. Each case runs in a fresh interpreter (the cache is process-wide and fixed at the
first compile)."""

import json
import os
import subprocess
import sys

import pytest

SNIPPET = """
import json, sys
import jax, jax.numpy as jnp
from placechange_jax.runtime.compile_cache import use_compile_cache
got = use_compile_cache(None if sys.argv[1] == "none" else sys.argv[1])
jax.block_until_ready(jax.jit(lambda x: jnp.sin(x) * 2.0 + 1.0)(jnp.arange(7.0)))
print(json.dumps({"got": got, "dir": jax.config.jax_compilation_cache_dir}))
"""


def _run(arg, env_dir=None):
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    if env_dir:
        env["JAX_COMPILATION_CACHE_DIR"] = str(env_dir)
    out = subprocess.run([sys.executable, "-c", SNIPPET, str(arg)], env=env, check=True,
                         capture_output=True, text=True).stdout  # fmt: skip
    return json.loads(out.strip().splitlines()[-1])


@pytest.mark.slow
def test_the_cache_is_written_where_paths_compile_cache_says(tmp_path):
    target = tmp_path / "root" / "jax"
    got = _run(target)
    assert got == {"got": str(target), "dir": str(target)}
    written = sorted(p.name for p in target.iterdir())
    assert written  # the jitted program was written
    again = _run(target)  # a second process: the same program's key is found, nothing is added
    assert again["got"] == str(target) and sorted(p.name for p in target.iterdir()) == written


@pytest.mark.slow
def test_a_users_cache_wins_and_null_turns_it_off(tmp_path):
    users, ours = tmp_path / "users", tmp_path / "ours"
    got = _run(ours, env_dir=users)
    assert got["got"] == str(users) and not ours.exists()
    assert _run("none") == {"got": None, "dir": None}
