"""The synthetic city on disk: resumable, parallel generation into the folder format.

``ensure_city`` writes ``ROOT/sequence.csv`` (no split column: both laps are the map),
``ROOT/changes.csv`` and ``ROOT/images/NNNNNN.{png,jpg}`` (docs/design.md §5) once, chunk by chunk,
and a ``COMPLETE.json`` marker last.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing
import shutil
from pathlib import Path

import cv2
import numpy as np

from placechange_jax.data.errors import DatasetError
from placechange_jax.data.sequence import Sequence, write_folder
from placechange_jax.data.synthetic.plan import GENERATOR_VERSION, SIZES, plan_city
from placechange_jax.data.synthetic.render import change_boxes, render_frame
from placechange_jax.runtime.files import atomic_path, write_json

# --------------------------------------------------------------------------- on disk


def city_root(
    data_dir: Path | str, size: str = "default", seed: int = 0, experience: bool = False
) -> Path:
    return Path(data_dir) / f"{'experience' if experience else 'city'}-{size}-s{int(seed)}"


def _meta(size: str, seed: int, experience: bool) -> dict:
    return {
        "generator_version": GENERATOR_VERSION,
        "size": size,
        "seed": int(seed),
        "experience": bool(experience),
        "params": dataclasses.asdict(SIZES[size]),
    }


def _write_json(path: Path, obj) -> None:
    write_json(path, obj, indent=1, sort_keys=True)


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _render_chunk(job: tuple[str, int, bool, str, int]) -> tuple[int, list]:
    """Renders and writes one chunk of frames; its box file is written after its images."""
    size, seed, experience, root, k = job
    plan = plan_city(size, seed, experience)
    root = Path(root)
    prm = plan.params
    names = plan.image_names
    rows = []
    params = (
        [cv2.IMWRITE_JPEG_QUALITY, 95] if prm.ext == ".jpg" else [cv2.IMWRITE_PNG_COMPRESSION, 3]
    )
    for i in range(k * prm.chunk, min((k + 1) * prm.chunk, len(plan))):
        img, ids = render_frame(plan, i)
        path = root / names[i]
        with atomic_path(path, keep_suffix=True) as tmp:  # cv2 picks the format by suffix
            if not cv2.imwrite(str(tmp), img, params):
                raise DatasetError(f"could not write frame {i} to {tmp}")
        rows += [[i, *map(float, b)] for b in change_boxes(plan, i, ids)]
    _write_json(root / ".progress" / f"chunk_{k:05d}.json", rows)
    return k, rows


def ensure_city(
    data_dir: Path | str,
    size: str = "default",
    seed: int = 0,
    *,
    experience: bool = False,
    workers: int = 1,
) -> Path:
    """Generates (once) the city in the docs/design.md §5 folder format and returns its root.

    The root is ``data_dir/city-{size}-s{seed}`` (``experience-...`` for the visual experience:
    one lap, no changes; use a different seed than the map's). Idempotent: when the marker
    ``COMPLETE.json`` (written last) matches :data:`GENERATOR_VERSION` and the size's
    parameters, nothing is touched. Generation is resumable per chunk of frames: an interrupted
    run picks up where it stopped; a folder of another version or size is regenerated.

    Args:
      data_dir: where generated cities live.
      size: ``tiny`` (tests), ``default`` (the demo) or ``malaga`` (benchmark scale).
      seed: the city.
      experience: the one-lap visual experience city instead of the two-lap map.
      workers: processes rendering chunks in parallel (output is identical for any value).

    Raises:
      DatasetError: unknown size, bad ``workers``, or a frame that cannot be written.
    """
    if size not in SIZES:
        raise DatasetError(f"synthetic city size={size!r}: expected one of {sorted(SIZES)}")
    if int(workers) < 1:
        raise DatasetError(f"ensure_city workers={workers!r}: must be >= 1")
    root = city_root(data_dir, size, seed, experience)
    meta = _meta(size, seed, experience)
    marker = root / "COMPLETE.json"
    if _read_json(marker) == meta and (root / "sequence.csv").is_file():
        return root
    progress = root / ".progress"
    if _read_json(progress / "params.json") != meta:
        for p in (root / "images", progress, marker, root / "sequence.csv", root / "changes.csv"):
            if p.is_dir():
                shutil.rmtree(p)
            elif p.exists():
                p.unlink()
        progress.mkdir(parents=True, exist_ok=True)
        _write_json(progress / "params.json", meta)
    marker.unlink(missing_ok=True)
    (root / "images").mkdir(parents=True, exist_ok=True)
    plan = plan_city(size, int(seed), bool(experience))
    n_chunks = -(-len(plan) // plan.params.chunk)
    todo = [k for k in range(n_chunks) if _read_json(progress / f"chunk_{k:05d}.json") is None]
    jobs = [(size, int(seed), bool(experience), str(root), k) for k in todo]
    if workers > 1 and len(jobs) > 1:
        with multiprocessing.get_context("spawn").Pool(int(workers)) as pool:
            for _ in pool.imap_unordered(_render_chunk, jobs):
                pass
    else:
        for job in jobs:
            _render_chunk(job)
    rows = []
    for k in range(n_chunks):
        got = _read_json(progress / f"chunk_{k:05d}.json")
        if got is None:
            raise DatasetError(f"{progress}/chunk_{k:05d}.json missing after generation")
        rows += got
    box_frame = np.array([r[0] for r in rows], np.int64)
    boxes = np.array([r[1:] for r in rows], np.float32).reshape(-1, 4)
    seq = Sequence(root, plan.image_names, plan.t, plan.xy, None, box_frame, boxes, root.name)
    write_folder(seq)
    _write_json(marker, meta)
    return root
