"""New images with a bank's own extractor settings: what ``placechange-query`` scores.

:func:`extractors` reads the bank's SIFT and LCF settings from its manifest and checks them
against this machine's extractors (a bank made with settings this version lacks is refused, not
silently re-extracted otherwise); :func:`extract` runs them over image files, one clear error
naming a file that cannot be read.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from placechange_jax.bank import model as B
from placechange_jax.config import LCFConfig, SiftConfig
from placechange_jax.errors import ConfigError, FeatureError
from placechange_jax.features import lcf as L
from placechange_jax.features import sift as S
from placechange_jax.features.store import sift_from_frames
from placechange_jax.runtime.progress import progress_bar

__all__ = ["extract", "extractors"]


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
