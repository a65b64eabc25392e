"""``placechange-query``: rank the changes in new images with a bank alone (no map, no features).

    placechange-query bank=RUN/bank 'images=[a.png,b.png]' ['positions=[[x,y],[x,y]]'] [top_k=100]
    placechange-query bank=RUN/bank images=DIR            # every image of the folder, sorted

Each image's SIFT (and, without positions, its LCF grid) is extracted with the bank's own
extractor settings; its place is the pose prior's (``pose``: the place of the nearest map pose,
the nearest place mean or the nearest keyframe) where a position is given, else the keyframe
whose LCF grid is nearest by NBNN (the "no GPS" case). The nuisance filter (the bank's Tn and
drop rule unless overridden) drops features, the anomaly score ranks the rest. The run dir gets
``changes.csv`` (one row per feature), ``query.json`` (one entry per image), one PNG per
image with its top-k changes drawn and ``index.html`` over them (place, top changes).
``query(cfg)`` is the plain function tests call.
"""

from __future__ import annotations

import csv
import dataclasses
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from placechange_jax import bank as B
from placechange_jax import ranking
from placechange_jax.apps.hydra_app import hydra_main, register_schema
from placechange_jax.config import ConfigError
from placechange_jax.data.readers import IMAGE_SUFFIXES
from placechange_jax.features import lcf as L
from placechange_jax.outputs.page import write_query_index
from placechange_jax.ranking import Head, Rule, Scorer
from placechange_jax.ranking.images import extract, extractors
from placechange_jax.ranking.select import Selection, keyframe_places, pose_places
from placechange_jax.runtime.files import atomic_write, write_json

log = logging.getLogger("placechange-query")

__all__ = ["QueryConfig", "query"]


@dataclass(frozen=True)
class QueryConfig:
    bank: str = "???"  # the bank directory (RUN/bank)
    images: Any = "???"  # a list of image paths, or a folder (every image in it, sorted)
    positions: Any = None  # one [x, y] (metres, the map's frame) per image; None = NBNN
    pose: str = "frame"  # with positions: frame (nearest map pose) | mean | keyframe
    places: Any = None  # restrict the selection to these place ids (e.g. one source's)
    top_k: int = 100  # changes drawn per image
    tn: float | None = None  # nuisance Tn override (default: the bank's)
    drop: str | None = None  # nuisance drop rule override: percent | decision | soft
    max_drop: float | None = None  # decision rule's cap override (default: the bank's)
    weight: float | None = None  # soft rule's nuisance weight override (default: the bank's)
    head: int | None = None  # survivors re-ordered by their support override (0: off)
    rest_weight: float | None = None  # the blend past the head override (0: off; the bank's)
    absent_weight: float | None = None  # the head's absence override (0: off; the bank's)
    absent_size: int | None = None  # the head's length where it reads the absence (0: head)
    figures: bool = True
    progress: bool = True
    output_dir: str | None = None  # Hydra's runtime.output_dir


# ----------------------------------------------------------------------------- inputs


def image_list(images: Any) -> list[Path]:
    """``images`` (a folder or a list of paths) -> paths; ConfigError naming a missing one."""
    if isinstance(images, str | Path) and Path(images).is_dir():
        paths = sorted(p for p in Path(images).iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not paths:
            raise ConfigError(f"images={images}: the folder holds no images ({IMAGE_SUFFIXES})")
        return paths
    if isinstance(images, str | Path):
        images = [images]
    paths = [Path(p) for p in images]
    if not paths or str(paths[0]) == "???":
        raise ConfigError("images: give 'images=[a.png,b.png]' or images=DIR")
    for i, p in enumerate(paths):
        if not p.is_file():
            raise ConfigError(f"images[{i}]={p}: no such image file")
    return paths


def position_array(positions: Any, n: int) -> np.ndarray | None:
    """``positions`` -> (n, 2) float64, or None; ConfigError when the count or shape is off."""
    if positions is None:
        return None
    try:
        xy = np.asarray(positions, np.float64)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"positions={positions!r}: expected [[x, y], ...] numbers") from e
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise ConfigError(f"positions: expected one [x, y] per image, got shape {xy.shape}")
    if len(xy) != n:
        raise ConfigError(f"positions: {len(xy)} positions for {n} images (one per image)")
    if not np.isfinite(xy).all():
        raise ConfigError("positions: every x, y must be a finite number")
    return xy


# ----------------------------------------------------------------------------- scoring


def score(
    bank: B.Bank, feats, place: np.ndarray, rule: Rule, head: Head | None = None, ref=None
) -> dict[str, np.ndarray]:
    """Every feature's scores and ranks under the bank's scorer, ``rule`` and ``head`` (None:
    the bank's own re-ordering of each query's head) (``ranking.rank``); ``ref`` (Q,) each
    query's reference map frame, which the head's absence reads (None or −1: none).

    Returns (Q, F) arrays ``anomaly``, ``nuisance`` (NaN without a nuisance predictor),
    ``keep``, ``score`` (what the survivors are ranked by), ``rank`` (1-based among survivors,
    0 where dropped or padding), ``mask``, ``xy``, ``size``.
    """
    predictors = ranking.Predictors.of_bank(bank)
    head = Head.of_manifest(bank.manifest.get("head")) if head is None else head
    x, padded = ranking.query_descriptors(feats, np.arange(feats.n_frames), predictors.scaling)
    scorer = Scorer.of(B.scorer_entry(bank.manifest))
    ref = np.full(len(place), -1, np.int64) if ref is None else np.asarray(ref, np.int64)
    r = ranking.rank(scorer, rule, predictors, x, padded.mask, place, head=head,
                     kp=padded.keypoints[..., :2], ref=ref)  # fmt: skip
    anomaly = np.asarray(r.anomaly)
    nuisance = np.full(anomaly.shape, np.nan, np.float32) if r.nuisance is None else r.nuisance
    return {"anomaly": anomaly, "nuisance": np.asarray(nuisance), "keep": r.keep,
            "score": r.score, "rank": r.rank, "mask": padded.mask,
            "xy": padded.keypoints[..., :2], "size": padded.keypoints[..., 2]}  # fmt: skip


# ----------------------------------------------------------------------------- outputs


def write_changes(path: Path, paths: list[Path], sel: Selection, s: dict) -> None:
    """``changes.csv``: one row per feature, each image's survivors by rank, then the dropped."""

    def write(f) -> None:
        w = csv.writer(f)
        w.writerow(["image", "place", "rank", "x", "y", "size", "anomaly_score",
                    "nuisance_score", "kept"])  # fmt: skip
        for i, p in enumerate(paths):
            n = int(s["mask"][i].sum())
            rank = s["rank"][i, :n]
            order = np.lexsort((np.arange(n), np.where(rank > 0, rank, n + 1)))
            for j in order:
                nu = s["nuisance"][i, j]
                w.writerow([str(p), int(sel.place[i]), int(rank[j]) or "",
                            f"{s['xy'][i, j, 0]:.2f}", f"{s['xy'][i, j, 1]:.2f}",
                            f"{s['size'][i, j]:.2f}", f"{s['anomaly'][i, j]:.6g}",
                            "" if np.isnan(nu) else f"{nu:.6g}", int(s["keep"][i, j])])  # fmt: skip

    atomic_write(path, write, text=True)  # a crash never leaves half a table


def draw_changes(image: Path, xy: np.ndarray, size: np.ndarray, rank: np.ndarray, top_k: int):
    """The image with its top-k survivors drawn (circle of the keypoint's size, rank label)."""
    img = cv2.imread(str(image), cv2.IMREAD_COLOR)
    top = np.flatnonzero((rank > 0) & (rank <= top_k))
    for j in top[np.argsort(-rank[top])]:  # the best drawn last, on top
        t = (rank[j] - 1) / max(top_k - 1, 1)  # 0 = best
        color = (0, int(255 * t), int(255 * (1 - t)))  # red (best) .. green
        c = (int(round(xy[j, 0])), int(round(xy[j, 1])))
        cv2.circle(img, c, max(2, int(size[j] / 2)), color, 2, cv2.LINE_AA)
        if rank[j] <= 10:
            cv2.putText(img, str(rank[j]), (c[0] + 4, c[1] - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                        color, 1, cv2.LINE_AA)  # fmt: skip
    return img


def query(cfg: QueryConfig) -> dict[str, Any]:
    """Selects each image's place, filters nuisances, ranks changes; writes the run dir.

    Returns ``{"images": [...per image: image, place, how, distance, n_features, n_kept,
    png...], "tn", "drop", "bank"}`` (also written as ``query.json``).
    """
    if not cfg.bank or cfg.bank == "???":
        raise ConfigError("bank: give bank=DIR (a run's bank/ folder)")
    bank = B.load(cfg.bank)
    paths = image_list(cfg.images)
    xy = position_array(cfg.positions, len(paths))
    sift_cfg, lcf_cfg, size = extractors(bank)
    if xy is None:
        B.check_extractor(bank.manifest, "lcf", L.lcf_identity(lcf_cfg, size))
    if cfg.top_k < 1:
        raise ConfigError(f"top_k={cfg.top_k}: must be >= 1")
    rule = Rule.of_manifest(bank.manifest["nuisance"], drop=cfg.drop, tn=cfg.tn,
                            max_drop=cfg.max_drop, weight=cfg.weight)  # fmt: skip
    head = Head.of_manifest(bank.manifest.get("head"), size=cfg.head, rest_weight=cfg.rest_weight,
                            absent_weight=cfg.absent_weight,
                            absent_size=cfg.absent_size)  # fmt: skip
    feats, grids = extract(paths, sift_cfg, None if xy is not None else lcf_cfg, size,
                           cfg.progress)  # fmt: skip
    if xy is not None:
        sel = pose_places(bank, xy, cfg.pose, cfg.places)
    else:
        normalized = bool(bank.manifest["config"]["upd"]["normalized"])
        sel = keyframe_places(bank, grids, normalized, cfg.places)
    s = score(bank, feats, sel.place, rule, head, sel.frame)
    out = Path(cfg.output_dir or "outputs/query").absolute()
    out.mkdir(parents=True, exist_ok=True)
    write_changes(out / "changes.csv", paths, sel, s)
    rows = []
    for i, p in enumerate(paths):
        png = None
        if cfg.figures:
            png = f"{i:04d}_{p.stem}.png"
            cv2.imwrite(str(out / png),
                        draw_changes(p, s["xy"][i], s["size"][i], s["rank"][i], cfg.top_k))  # fmt: skip
        rows.append({"image": str(p), "place": int(sel.place[i]), "how": sel.how,
                     "distance": float(sel.distance[i]), "n_features": int(s["mask"][i].sum()),
                     "n_kept": int(s["keep"][i].sum()), "png": png})  # fmt: skip
    empty = [r["image"] for r in rows if r["n_features"] and not r["n_kept"]]
    if empty:
        log.warning(
            "%d of %d images keep no feature after the nuisance filter (drop=%s): %s",
            len(empty), len(rows), rule.drop, ", ".join(empty[:5]) + (" …" if len(empty) > 5 else ""),
        )  # fmt: skip
    result = {"bank": str(Path(cfg.bank).absolute()), "version": B.current_version(cfg.bank),
              "tn": rule.tn, "drop": rule.drop, "max_drop": rule.max_drop, "weight": rule.weight,
              "images": rows}  # fmt: skip
    write_json(out / "query.json", result, indent=1)
    if cfg.figures:  # index.html over the PNGs
        write_query_index(out / "index.html", result, s)
    return {**result, "scores": s, "selection": sel}


# ----------------------------------------------------------------------------- Hydra app


def _job(dcfg) -> None:
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import OmegaConf

    # Hydra's run dir: output_dir=DIR (hydra.run.dir follows it, conf/query.yaml) or hydra.run.dir
    cfg = dataclasses.replace(OmegaConf.to_object(dcfg),
                              output_dir=HydraConfig.get().runtime.output_dir)  # fmt: skip
    result = query(cfg)
    for r in result["images"]:
        print(f"{r['image']}: place {r['place']} ({r['how']}), "
              f"{r['n_kept']}/{r['n_features']} features kept")  # fmt: skip


def main() -> None:
    """The ``placechange-query`` console script (Hydra; config ``conf/query.yaml``); the
    project's errors end it with one line (errors.py), not a traceback."""
    register_schema("query_schema", QueryConfig)
    hydra_main("placechange-query", "query", _job)()


if __name__ == "__main__":
    main()
