"""The synthetic city on disk: resumable, parallel generation into the folder format.

``ensure_city`` writes ``ROOT/sequence.csv`` (no split column: both laps are the map),
``ROOT/changes.csv`` (with each box's kind, a moved object's old position and the removed
objects' rows), ``ROOT/images/NNNNNN.{png,jpg}`` and ``ROOT/nuisance/images/NNNNNN.*.png`` (the
vegetation of each frame) (docs/design.md §5) once, chunk by chunk, and the markers
``COMPLETE.json`` (images) and ``TRUTH.json`` (kinds and nuisances) last. A city written before
the kinds existed keeps its images: only the truth is rendered again, and its bytes never change.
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
from placechange_jax.data.readers import nuisance_name
from placechange_jax.data.sequence import Sequence, write_folder
from placechange_jax.data.synthetic.plan import GENERATOR_VERSION, SIZES, plan_city
from placechange_jax.data.synthetic.render import change_boxes, frame_truth, render_frame
from placechange_jax.runtime.files import atomic_path, write_json

# --------------------------------------------------------------------------- on disk


def city_root(
    data_dir: Path | str, size: str = "default", seed: int = 0, experience: bool = False
) -> Path:
    return Path(data_dir) / f"{'experience' if experience else 'city'}-{size}-s{int(seed)}"


# Version of what TRUTH.json vouches for (kinds, old positions, removed boxes, nuisance masks);
# bumping it re-renders the truth of every city on disk but never its images.
TRUTH_VERSION = 1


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


def _write_png(path: Path, img: np.ndarray, params: list[int]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path, keep_suffix=True) as tmp:  # cv2 picks the format by suffix
        if not cv2.imwrite(str(tmp), img, params):
            raise DatasetError(f"could not write {path} (to {tmp})")


def _render_chunk(job: tuple[str, int, bool, str, int, bool]) -> int:
    """Renders one chunk of frames and writes its truth (and, with ``images``, its images).

    Writes ``.progress/truth_K.json`` (boxes, kinds, old positions, removed boxes) after the
    chunk's nuisance masks and, with ``images``, ``.progress/chunk_K.json`` (the boxes, as
    before the kinds existed) after its images.
    """
    size, seed, experience, root, k, images = job
    plan = plan_city(size, seed, experience)
    root = Path(root)
    prm = plan.params
    names = plan.image_names
    rows, truth = [], {"boxes": [], "removed": []}
    params = (
        [cv2.IMWRITE_JPEG_QUALITY, 95] if prm.ext == ".jpg" else [cv2.IMWRITE_PNG_COMPRESSION, 3]
    )
    for i in range(k * prm.chunk, min((k + 1) * prm.chunk, len(plan))):
        img, ids = render_frame(plan, i)
        if images:
            _write_png(root / names[i], img, params)
            rows += [[i, *map(float, b)] for b in change_boxes(plan, i, ids)]
        got = frame_truth(plan, i, ids)
        _write_png(root / nuisance_name(names[i]), got.nuisance.astype(np.uint8) * 255,
                   [cv2.IMWRITE_PNG_COMPRESSION, 3])  # fmt: skip
        for b, kind, old in zip(got.boxes, got.kinds, got.moved_from, strict=True):
            frm = [float(v) for v in old] if np.isfinite(old).all() else None
            truth["boxes"].append([i, *map(float, b), kind, frm])
        truth["removed"] += [[i, *map(float, b)] for b in got.removed]
    _write_json(root / ".progress" / f"truth_{k:05d}.json", truth)
    if images:
        _write_json(root / ".progress" / f"chunk_{k:05d}.json", rows)
    return k


def _city_sequence(root: Path, plan, progress: Path, n_chunks: int) -> Sequence:
    """The city's Sequence from the chunk files; the truth's boxes must be the chunks' boxes."""
    rows, truth = [], {"boxes": [], "removed": []}
    for k in range(n_chunks):
        got = _read_json(progress / f"chunk_{k:05d}.json")
        tr = _read_json(progress / f"truth_{k:05d}.json")
        if got is None or tr is None:
            raise DatasetError(f"{progress}/chunk_{k:05d}.json or truth_{k:05d}.json missing "
                               "after generation")  # fmt: skip
        rows += got
        truth["boxes"] += tr["boxes"]
        truth["removed"] += tr["removed"]
    box_frame = np.array([r[0] for r in rows], np.int64)
    boxes = np.array([r[1:] for r in rows], np.float32).reshape(-1, 4)
    t_frame = np.array([r[0] for r in truth["boxes"]], np.int64)
    t_boxes = np.array([r[1:5] for r in truth["boxes"]], np.float32).reshape(-1, 4)
    if not (np.array_equal(t_frame, box_frame) and np.array_equal(t_boxes, boxes)):
        raise DatasetError(
            f"{root}: the re-rendered truth's boxes differ from the boxes written with the "
            "images (a city from another generator?); delete the folder to regenerate it"
        )
    nan4 = [float("nan")] * 4
    return Sequence(
        root, plan.image_names, plan.t, plan.xy, None, box_frame, boxes, root.name,
        box_kind=tuple(r[5] for r in truth["boxes"]),
        box_from=np.array([r[6] or nan4 for r in truth["boxes"]], np.float32).reshape(-1, 4),
        removed_frame=np.array([r[0] for r in truth["removed"]], np.int64),
        removed_boxes=np.array([r[1:] for r in truth["removed"]], np.float32).reshape(-1, 4),
        nuisance=tuple(nuisance_name(n) for n in plan.image_names),
    )  # fmt: skip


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
    one lap, no changes; use a different seed than the map's). Idempotent: when the markers
    ``COMPLETE.json`` and ``TRUTH.json`` (written last) match :data:`GENERATOR_VERSION`,
    :data:`TRUTH_VERSION` and the size's parameters, nothing is touched; when only
    ``TRUTH.json`` is missing or old, the frames are rendered again for their truth (kinds,
    removed boxes, nuisance masks) and the images are left as they are. Generation is resumable per chunk of frames: an interrupted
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
    truth_meta = {**meta, "truth_version": TRUTH_VERSION}
    marker, truth_marker = root / "COMPLETE.json", root / "TRUTH.json"
    images_done = _read_json(marker) == meta and (root / "sequence.csv").is_file()
    if images_done and _read_json(truth_marker) == truth_meta:
        return root
    progress = root / ".progress"
    if not images_done:
        if _read_json(progress / "params.json") != meta:
            for p in (root / "images", root / "nuisance", progress, marker, truth_marker,
                      root / "sequence.csv", root / "changes.csv"):  # fmt: skip
                if p.is_dir():
                    shutil.rmtree(p)
                elif p.exists():
                    p.unlink()
            progress.mkdir(parents=True, exist_ok=True)
            _write_json(progress / "params.json", meta)
        marker.unlink(missing_ok=True)
    # else: only the truth is missing (a city written before it existed); the images, and
    # COMPLETE.json that vouches for them, stay as they are.
    truth_marker.unlink(missing_ok=True)
    progress.mkdir(parents=True, exist_ok=True)
    (root / "images").mkdir(parents=True, exist_ok=True)
    plan = plan_city(size, int(seed), bool(experience))
    n_chunks = -(-len(plan) // plan.params.chunk)
    jobs = []
    for k in range(n_chunks):
        images = _read_json(progress / f"chunk_{k:05d}.json") is None
        if images or _read_json(progress / f"truth_{k:05d}.json") is None:
            jobs.append((size, int(seed), bool(experience), str(root), k, images))
    if workers > 1 and len(jobs) > 1:
        with multiprocessing.get_context("spawn").Pool(int(workers)) as pool:
            for _ in pool.imap_unordered(_render_chunk, jobs):
                pass
    else:
        for job in jobs:
            _render_chunk(job)
    write_folder(_city_sequence(root, plan, progress, n_chunks))
    if not images_done:
        _write_json(marker, meta)
    _write_json(truth_marker, truth_meta)
    return root
