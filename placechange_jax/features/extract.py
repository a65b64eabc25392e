"""The extraction driver: cached, chunked, resumable, parallel SIFT and LCF extraction.

``extract_sift(seq, cfg, cache_dir)`` / ``extract_lcf(seq, cfg, cache_dir)`` return the arrays of
a sequence, computing them only when their cache entry (``cache_dir/<what>-<key>/``, see
:mod:`placechange_jax.features.store`) is not complete yet: the missing chunks are computed in
``features.workers`` processes, each written as soon as it is done, then merged (the steps are
in :func:`_extract`, the processes in :func:`_run_tasks`). A missing or corrupt image raises
:class:`FeatureError` naming the file and frame; chunks finished before it stay on disk, so
fixing the image and calling again resumes the run.

As with any ``spawn`` pool, a script that calls these with ``workers != 1`` must guard its entry
point with ``if __name__ == "__main__":`` (the workers re-import the main module).
"""

from __future__ import annotations

import dataclasses
import datetime
import multiprocessing as mp
import os
import shutil
from collections.abc import Callable
from collections.abc import Sequence as Seq
from concurrent.futures import FIRST_EXCEPTION, ProcessPoolExecutor, wait
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from placechange_jax.config import FeaturesConfig, SiftConfig
from placechange_jax.data.sequence import Sequence
from placechange_jax.features import lcf, sift, store
from placechange_jax.features.store import FeatureError, LCFGrid, SiftFeatures
from placechange_jax.runtime.files import atomic_write
from placechange_jax.runtime.progress import progress_bar

__all__ = [
    "extract_lcf",
    "extract_lcf_images",
    "extract_sift",
    "extract_sift_images",
    "n_workers",
]


def extract_sift(
    seq: Sequence, cfg: FeaturesConfig, cache_dir: str | Path, *, mmap_mode: str | None = None
) -> SiftFeatures:
    """SIFT of every frame of ``seq`` (CSR), from the cache or extracted once into it.

    Args:
      seq: the sequence.
      cfg: features config (``cfg.sift`` selects the extractor; workers/chunk_size/progress).
      cache_dir: root of the feature cache.
      mmap_mode: ``"r"`` memory-maps the cached arrays instead of reading them.
    """
    identity = sift.sift_identity(cfg.sift)
    entry = _extract(
        seq, "sift", cfg.sift, identity, cfg, Path(cache_dir), lambda: ((), identity, {})
    )
    return store.load_sift(entry, mmap_mode)


def extract_lcf(
    seq: Sequence, cfg: FeaturesConfig, cache_dir: str | Path, *, mmap_mode: str | None = None
) -> LCFGrid:
    """LCF grids of every frame of ``seq``, from the cache or extracted once into it.

    Args:
      seq: the sequence.
      cfg: features config (``cfg.lcf`` selects the extractor; workers/chunk_size/progress).
      cache_dir: root of the feature cache.
      mmap_mode: ``"r"`` memory-maps the cached grid instead of reading it.
    """
    identity = lcf.lcf_identity(cfg.lcf)  # raises on a missing weights file, before any work
    dtype = lcf.storage_dtype(cfg.lcf)

    def prepare() -> tuple[tuple, str, dict[str, Any]]:
        size = lcf.frame_size(cfg.lcf, seq.path(0))  # reads frame 0 only for a 0 setting
        meta = {
            "grid_shape": list(lcf.lcf_grid_shape(cfg.lcf, size)),
            "image_size": list(size),
            "dtype": dtype.name,
        }
        return (size,), lcf.lcf_identity(cfg.lcf, size), meta

    entry = _extract(seq, "lcf", cfg.lcf, identity, cfg, Path(cache_dir), prepare)
    return store.load_lcf(entry, mmap_mode)


def extract_sift_images(paths: Seq[str | Path], sift_cfg: SiftConfig) -> SiftFeatures:
    """SIFT of a list of image paths, in-process and uncached (e.g. query images, the experience)."""
    return sift.sift_images(paths, sift_cfg)


def extract_lcf_images(paths: Seq[str | Path], cfg: FeaturesConfig) -> LCFGrid:
    """LCF of a list of image paths, in-process and uncached."""
    return lcf.lcf_images(paths, cfg.lcf)


# ----------------------------------------------------------------------------------------------


def _chunk_fn(what: str) -> Callable[[Seq[str], int, Any], dict]:
    # Looked up at call time (not bound at import) so tests can monkeypatch the modules.
    return sift.sift_chunk if what == "sift" else lcf.lcf_chunk


def _array_names(what: str) -> tuple[list[str], str]:
    """(arrays every chunk holds, the one whose first axis counts frames)."""
    if what == "sift":
        return ["descriptors", "keypoints", "counts"], "counts"
    return ["grid"], "grid"


def _run_chunk(what: str, ext_cfg: Any, args: tuple, paths: Seq[str], start: int, out: str) -> int:
    """Computes one chunk and writes it atomically to ``out``; returns its frame count."""
    arrays = _chunk_fn(what)(paths, start, ext_cfg, *args)
    atomic_write(Path(out), lambda f: np.savez(f, **arrays), fsync=True)  # a resumed run trusts it
    return len(paths)


def _init_worker() -> None:
    cv2.setNumThreads(1)


def n_workers(cfg: FeaturesConfig) -> int:
    """``features.workers`` as a number of processes (extraction, rendering a synthetic city):
    0 = one per core. The one reading of the setting, for every stage and app that starts them."""
    return cfg.workers if cfg.workers > 0 else (os.cpu_count() or 1)


def _n_workers(cfg: FeaturesConfig, what: str, ext_cfg: Any, n_pending: int) -> int:
    """Processes for ``n_pending`` chunks: :func:`n_workers`, at most one per chunk (1: this
    process). The ``vgg16`` LCF extractor always runs in this process: the compiled trunk
    already uses every core / the accelerator."""
    if what == "lcf" and ext_cfg.extractor == "vgg16":
        return 1
    return max(1, min(n_workers(cfg), n_pending))


def _extract(
    seq: Sequence,
    what: str,
    ext_cfg: Any,
    identity: str,
    cfg: FeaturesConfig,
    cache_dir: Path,
    prepare: Callable[[], tuple[tuple, str, dict[str, Any]]],
) -> Path:
    """Makes sure the cache entry of ``what`` for ``seq`` is complete; returns its folder.

    1. A complete entry (meta.json present) is returned at once: nothing is extracted, no
       worker starts.
    2. Otherwise frames are cut into chunks of ``cfg.chunk_size``; chunks already on disk from
       an interrupted run are kept, the others are computed (:func:`_run_tasks`) and each
       written atomically (``chunks/chunk_000012.npz``) as soon as it is done.
    3. When all chunks exist they are merged into the final arrays (temporary names, then
       renamed), meta.json is written last, and the chunks are deleted.

    Args:
      seq: the sequence.
      what: ``"sift"`` or ``"lcf"``.
      ext_cfg: the extractor's config (part of the cache key).
      identity: the extractor identity for the cache key.
      cfg: features config (workers, chunk_size, progress).
      cache_dir: cache root.
      prepare: called only when extraction is needed; returns (extra chunk-function args,
        identity stored in meta.json, extra meta.json fields).
    """
    key = store.cache_key(seq, what, ext_cfg, identity)
    entry = store.entry_dir(cache_dir, what, key)
    if store.is_complete(entry):
        if (entry / "chunks").exists():  # a run killed after meta.json, before the cleanup
            shutil.rmtree(entry / "chunks", ignore_errors=True)
        return entry
    n = len(seq)
    if n == 0:
        raise FeatureError(
            f"dataset {seq.name!r}: the sequence has no frames to extract {what} from"
        )
    if cfg.chunk_size < 1:
        raise FeatureError(f"features.chunk_size={cfg.chunk_size}: must be >= 1")
    with store.locked(entry):
        if store.is_complete(entry):  # another process finished it while we waited
            return entry
        args, stored_identity, extra_meta = prepare()
        names, frames_key = _array_names(what)
        ranges = store.chunk_ranges(n, cfg.chunk_size)
        pending = store.prepare_chunks(entry, n, cfg.chunk_size, names, frames_key)
        paths = [str(p) for p in seq.paths()]
        tasks = [
            (
                what,
                ext_cfg,
                args,
                paths[ranges[c][0] : ranges[c][1]],
                ranges[c][0],
                str(store.chunk_path(entry, c)),
            )
            for c in pending
        ]
        done = n - sum(len(t[3]) for t in tasks)
        workers = _n_workers(cfg, what, ext_cfg, len(tasks))
        with progress_bar(f"{what} {seq.name}", n, completed=done, unit="frames",
                          enabled=cfg.progress) as advance:  # fmt: skip
            _run_tasks(tasks, workers, advance)
        merge = store.merge_sift_chunks if what == "sift" else store.merge_lcf_chunks
        n_rows = merge(entry, len(ranges))
        meta = {
            "format_version": store.FORMAT_VERSION,
            "what": what,
            "key": key,
            "extractor": stored_identity,
            "config": dataclasses.asdict(ext_cfg),
            "n_frames": n,
            "dataset": seq.name,
            "root": str(seq.root),
            "chunk_size": cfg.chunk_size,
            "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
            **({"n_features": n_rows} if what == "sift" else {}),
            **extra_meta,
        }
        store.finish_entry(entry, meta)
    return entry


def _run_tasks(tasks: list[tuple], workers: int, advance: Callable[[int], None]) -> None:
    """Runs chunk tasks in-process (workers == 1) or in a spawn process pool.

    The pool uses a ``spawn`` context (JAX does not survive ``fork``), and every worker runs
    with ``cv2.setNumThreads(1)`` (:func:`_init_worker`).

    On the first failure no new chunk is started; chunks already running finish and are kept;
    the failure is re-raised.
    """
    if workers <= 1:
        for t in tasks:
            advance(_run_chunk(*t))
        return
    ctx = mp.get_context("spawn")
    with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker) as pool:
        futures = {pool.submit(_run_chunk, *t) for t in tasks}
        while futures:
            finished, futures = wait(futures, return_when=FIRST_EXCEPTION)
            for fut in finished:
                if fut.exception() is not None:
                    for other in futures:
                        other.cancel()
                    raise fut.exception()
                advance(fut.result())
