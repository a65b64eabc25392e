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
from typing import Any, NamedTuple

import cv2
import jax.numpy as jnp
import numpy as np

from placechange_jax import bank as B
from placechange_jax.apps.hydra_app import hydra_main, register_schema
from placechange_jax.config import ConfigError, LCFConfig, SiftConfig
from placechange_jax.data.readers import IMAGE_SUFFIXES
from placechange_jax.evaluation import (
    nuisance_filter,
    query_descriptors,
    ranking_scores,
    survivor_order,
)
from placechange_jax.features import lcf as L
from placechange_jax.features import sift as S
from placechange_jax.features.store import FeatureError, sift_from_frames
from placechange_jax.ops.nbnn import nbnn_distances
from placechange_jax.outputs.page import write_query_index
from placechange_jax.predictors.scoring import Scorer, anomaly_scores
from placechange_jax.runtime.files import atomic_write, write_json
from placechange_jax.runtime.progress import progress_bar

log = logging.getLogger("placechange-query")

__all__ = ["QueryConfig", "Selection", "keyframe_places", "pose_places", "query"]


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
    figures: bool = True
    progress: bool = True
    output_dir: str | None = None  # Hydra's runtime.output_dir


class Selection(NamedTuple):
    place: np.ndarray  # (Q,) selected place
    how: str  # pose:<mode> | keyframe-nbnn
    distance: np.ndarray  # (Q,) metres (pose) or NBNN distance (keyframe) to the chosen place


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


def extractors(bank: B.Bank) -> tuple[SiftConfig, LCFConfig, tuple[int, int]]:
    """The bank's SIFT and LCF settings, checked against what this machine extracts."""
    ex = bank.manifest["extractor"]
    sift_cfg = _settings(bank.manifest, "sift", SiftConfig)
    B.check_extractor(bank.manifest, "sift", S.sift_identity(sift_cfg))
    size = tuple(ex["lcf"]["image_size"])
    lcf_cfg = dataclasses.replace(
        _settings(bank.manifest, "lcf", LCFConfig), image_width=size[0], image_height=size[1]
    )
    return sift_cfg, lcf_cfg, size


def _settings(manifest: dict, what: str, cls: type) -> Any:
    """The bank's ``what`` extractor settings as ``cls``; BankError on a setting unknown here."""
    given = manifest["extractor"][what]["config"]
    unknown = sorted(set(given) - {f.name for f in dataclasses.fields(cls)})
    if unknown:
        raise B.BankError(
            f"{what} extractor mismatch: the bank was made with "
            f"{manifest['extractor'][what]['identity']!r} and settings {unknown} this version's "
            f"{what} extractor does not have (re-extract with its settings or retrain the bank)"
        )
    return cls(**given)


def extract(paths: list[Path], sift_cfg: SiftConfig, lcf_cfg: LCFConfig | None, size, progress):
    """SIFT of every image (and its LCF grid when ``lcf_cfg``); ConfigError naming a bad file."""
    detector, dense = S.make_detector(sift_cfg), cv2.SIFT_create()
    per_frame, grids = [], []
    with progress_bar("query images", len(paths), unit="images",
                      enabled=progress and len(paths) > 1) as advance:  # fmt: skip
        for i, p in enumerate(paths):
            try:
                per_frame.append(S.sift_image(p, i, sift_cfg, detector))
                if lcf_cfg is not None and lcf_cfg.extractor == "dense_sift":
                    grids.append(L.dense_sift(S.read_image(p, i), lcf_cfg, dense, size))
                elif lcf_cfg is not None:
                    grids.append(L.lcf_chunk([p], i, lcf_cfg, size)["grid"][0])
            except FeatureError as e:
                raise ConfigError(f"images[{i}]={p}: {e}") from e
            advance()
    grid = None if lcf_cfg is None else np.stack(grids).astype(L.storage_dtype(lcf_cfg))
    return sift_from_frames(per_frame, S.sift_identity(sift_cfg)), grid


# ----------------------------------------------------------------------------- place selection


def _candidates(n_places: int, places: Any) -> np.ndarray:
    if places is None:
        return np.arange(n_places)
    ids = np.asarray(list(places), np.int64)
    if ids.size == 0 or ids.min() < 0 or ids.max() >= n_places:
        raise ConfigError(f"places={list(places)}: ids must lie in 0..{n_places - 1}")
    return ids


def pose_places(bank: B.Bank, xy: np.ndarray, mode: str = "frame", places: Any = None) -> Selection:
    """The pose prior: each position's place by the nearest map pose / place mean / keyframe."""
    cand = _candidates(bank.n_places, places)
    if mode == "frame":
        rows = np.flatnonzero(np.isin(bank.track.place, cand))
        ref_xy, ref_place = bank.track.xy[rows], bank.track.place[rows]
    elif mode in ("mean", "keyframe"):
        pos = bank.places.mean_xy if mode == "mean" else bank.places.keyframe_xy
        ref_xy, ref_place = pos[cand], cand
    else:
        raise ConfigError(f"pose={mode!r}: expected frame | mean | keyframe")
    d = np.linalg.norm(xy[:, None, :] - ref_xy[None, :, :], axis=-1)  # (Q, R)
    best = d.argmin(1)
    return Selection(ref_place[best].astype(np.int64), f"pose:{mode}", d[np.arange(len(xy)), best])


def keyframe_places(
    bank: B.Bank, grids: np.ndarray, normalized: bool = True, places: Any = None
) -> Selection:
    """NBNN image-to-class: each image's place is the keyframe nearest its LCF grid.

    Args:
      bank: the bank (its keyframe grids (K, G, C)).
      grids: (Q, G, C) the query images' LCF grids (the bank's extractor and size).
      normalized: NBNN mean instead of sum (the bank's ``upd.normalized``).
      places: optional candidate place ids.
    """
    cand = _candidates(bank.n_places, places)
    keys = jnp.asarray(bank.places.keyframe_grid[cand])  # (K, G, C)
    if grids.shape[1:] != keys.shape[1:]:
        raise B.BankError(
            f"query LCF grids are {grids.shape[1:]}, the bank's keyframe grids {keys.shape[1:]}"
        )
    dist = np.stack([
        np.asarray(nbnn_distances(jnp.broadcast_to(jnp.asarray(g), keys.shape), keys,
                                  normalized=normalized))
        for g in grids
    ])  # fmt: skip  # (Q, K)
    best = dist.argmin(1)
    return Selection(
        cand[best].astype(np.int64), "keyframe-nbnn", dist[np.arange(len(grids)), best]
    )


# ----------------------------------------------------------------------------- scoring


def score(
    bank: B.Bank,
    feats,
    place: np.ndarray,
    tn: float,
    drop: str,
    max_drop: float = 1.0,
    weight: float = 0.5,
) -> dict[str, np.ndarray]:
    """Anomaly and nuisance scores of every feature and the nuisance filter's survivors.

    Returns (Q, F) arrays ``anomaly``, ``nuisance`` (NaN without a nuisance predictor),
    ``keep``, ``rank`` (1-based among survivors by anomaly score — under the soft rule less
    ``weight`` x the nuisance score — 0 where dropped or padding),
    ``mask``, ``xy``, ``size``.
    """
    family, nfamily = B.family_of(bank.manifest), B.family_of(bank.manifest, "nuisance")
    x, padded = query_descriptors(feats, np.arange(feats.n_frames), bank.manifest["scaling"])
    anomaly = np.asarray(anomaly_scores(
        Scorer.of(B.scorer_entry(bank.manifest)), x, padded.mask, place, family=family,
        bank=bank.anomaly, memory=bank.memory, scaling=bank.manifest["scaling"],
        source=bank.places.source,
    ))  # fmt: skip
    nuisance = None
    if bank.nuisance is not None:
        nuisance = np.asarray(B.score_queries(nfamily, bank.nuisance, x, place))
    keep = np.asarray(nuisance_filter(nuisance, padded.mask, tn, drop, max_drop))
    ranked = np.asarray(ranking_scores(anomaly, nuisance, padded.mask, drop, weight))
    if nuisance is None:
        nuisance = np.full(anomaly.shape, np.nan, np.float32)
    order = survivor_order(ranked, keep)  # (Q, F) survivors first, best first
    rank = np.zeros(anomaly.shape, np.int64)
    np.put_along_axis(rank, order, np.arange(1, anomaly.shape[1] + 1)[None], axis=1)
    rank = np.where(keep, rank, 0)
    return {"anomaly": anomaly, "nuisance": nuisance, "keep": np.asarray(keep), "rank": rank,
            "mask": padded.mask, "xy": padded.keypoints[..., :2],
            "size": padded.keypoints[..., 2]}  # fmt: skip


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
    tn = bank.manifest["nuisance"]["tn"] if cfg.tn is None else float(cfg.tn)
    if not 0 <= tn < 100:
        raise ConfigError(f"tn={tn}: Tn is a percentage in [0, 100)")
    drop = cfg.drop or bank.manifest["nuisance"]["drop"]
    # banks written before the cap existed drop without one
    max_drop = (
        bank.manifest["nuisance"].get("max_drop", 1.0) if cfg.max_drop is None else cfg.max_drop
    )
    if not 0 < float(max_drop) <= 1:
        raise ConfigError(f"max_drop={max_drop}: a share of the features in (0, 1]")
    # banks written before the soft rule existed never use the weight
    weight = bank.manifest["nuisance"].get("weight", 0.5) if cfg.weight is None else cfg.weight
    if not float(weight) >= 0:
        raise ConfigError(f"weight={weight}: the nuisance score's weight must be >= 0")
    feats, grids = extract(paths, sift_cfg, None if xy is not None else lcf_cfg, size,
                           cfg.progress)  # fmt: skip
    if xy is not None:
        sel = pose_places(bank, xy, cfg.pose, cfg.places)
    else:
        normalized = bool(bank.manifest["config"]["upd"]["normalized"])
        sel = keyframe_places(bank, grids, normalized, cfg.places)
    s = score(bank, feats, sel.place, tn, drop, float(max_drop), float(weight))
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
            len(empty), len(rows), drop, ", ".join(empty[:5]) + (" …" if len(empty) > 5 else ""),
        )  # fmt: skip
    result = {"bank": str(Path(cfg.bank).absolute()), "version": B.current_version(cfg.bank),
              "tn": tn, "drop": drop, "max_drop": float(max_drop), "weight": float(weight),
              "images": rows}  # fmt: skip
    write_json(out / "query.json", result, indent=1)
    if cfg.figures:  # index.html over the PNGs
        write_query_index(out / "index.html", result, s)
    return {**result, "scores": s, "selection": sel}


# ----------------------------------------------------------------------------- Hydra app


def _job(dcfg) -> None:
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import OmegaConf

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
