"""JAX's persistent compilation cache under ``paths.compile_cache``: a later run reuses the
compiled programs of an earlier one instead of compiling them again.

Most of a warm run's seconds outside the kernels are XLA compiles (each bank's solver, the
memory's k-NN, the self-novelty blocks, the ranking); they depend only on shapes, dtypes and
JAX's version, so ``pipeline.run`` points JAX's own on-disk cache (keyed by all of that) at the
project's cache root before anything compiles. Every compile is kept (they are small: ~0.6 MB
for the default city). A user's ``JAX_COMPILATION_CACHE_DIR`` wins; ``paths.compile_cache=null``
turns it off. It takes effect in a process that has not compiled yet (the console scripts); a
damaged entry is JAX's warning and a compile, never a wrong result.
"""

from __future__ import annotations

from pathlib import Path

import jax

__all__ = ["use_compile_cache"]


def use_compile_cache(path: str | None) -> str | None:
    """Points JAX's persistent compilation cache at ``path`` (created) unless one is set already;
    returns the directory in use (None: none)."""
    current = jax.config.jax_compilation_cache_dir
    if current or not path:
        return current or None
    Path(path).mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)  # every compile
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return str(path)
