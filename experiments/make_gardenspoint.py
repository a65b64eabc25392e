"""A real walk as a change-detection set: Gardens Point Walking with TSUNAMI objects pasted in.

    python -m experiments.make_gardenspoint --gardenspoint PATH --tsunami PATH --out DIR \
        [--map day_left] [--revisit day_right] [--split 100] [--seed 0] [--sheet FILE.jpg]

Writes two folder datasets (docs/design.md §5.2; :mod:`placechange_jax.data.gardens`):
``DIR/val`` (frames 0 .. split-1: choose settings here) and ``DIR/report`` (frames split .. end:
report here). In each, the ``--map`` traversal is the map and the ``--revisit`` traversal the
queries, about half of its frames with 1-2 real objects pasted in (exact change masks and
``kind=added`` boxes); the validation half's objects are cut from TSUNAMI pairs 0-49, the report
half's from pairs 50-99, so the halves share no object. Run the pipeline on one with

    placechange dataset=gardenspoint dataset.root=DIR/val

(``conf/dataset/gardenspoint.yaml``: the folder reader with the route's settings).
``--sheet`` writes a contact sheet of pasted frames (map | revisit with the change boxes).
Your own walk: ``--gardenspoint`` any folder holding two traversal folders of the same length,
named by ``--map`` / ``--revisit``. About 1 min on 2 cores (400 frames of 960x540).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from placechange_jax.data.folder import load_folder
from placechange_jax.data.gardens import PasteConfig, convert_walk, cutouts
from placechange_jax.data.readers import list_images
from placechange_jax.outputs.figures import draw_boxes


def contact_sheet(root: Path, out: Path, n: int = 6, width: int = 360) -> Path:
    """``n`` pasted query frames of the folder dataset ``root``, each beside its map frame
    (change boxes drawn on the query), resized to ``width`` px per image, as one JPEG."""
    seq = load_folder(root, check_images=False)
    frames = [int(f) for f in np.unique(seq.box_frame)]
    if not frames:
        raise SystemExit(f"{root}: no pasted frame to show")
    pick = [frames[int(round(j))] for j in np.linspace(0, len(frames) - 1, min(n, len(frames)))]
    n_map = int(seq.map_mask.sum())
    rows = []
    for q in pick:
        ref = cv2.imread(str(seq.path(q - n_map)))  # map frame i sits n_map frames earlier
        img = draw_boxes(cv2.imread(str(seq.path(q))), seq.boxes_of(q))
        pair = [
            cv2.resize(x, (width, int(round(x.shape[0] * width / x.shape[1])))) for x in (ref, img)
        ]
        rows.append(np.concatenate(pair, axis=1))
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), np.concatenate(rows, axis=0), [cv2.IMWRITE_JPEG_QUALITY, 85]):
        raise OSError(f"could not write {out}")
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gardenspoint", type=Path, required=True, help="folder of the traversals")
    ap.add_argument("--tsunami", type=Path, required=True, help="TSUNAMI: t0/ t1/ mask/")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--map", default="day_left")
    ap.add_argument("--revisit", default="day_right")
    ap.add_argument("--split", type=int, default=100, help="first frame of the report half")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sheet", type=Path, default=None, help="contact sheet JPEG (val half)")
    args = ap.parse_args(argv)
    map_dir, revisit_dir = args.gardenspoint / args.map, args.gardenspoint / args.revisit
    n = len(list_images(map_dir))
    cfg = PasteConfig(seed=args.seed)
    halves = {
        "val": (range(0, args.split), range(0, 50)),
        "report": (range(args.split, n), range(50, 100)),
    }
    for name, (frames, pairs) in halves.items():
        pieces = cutouts(args.tsunami, pairs)
        root = convert_walk(map_dir, revisit_dir, pieces, args.out / name, frames=frames, cfg=cfg)
        seq = load_folder(root)
        n_q = int((seq.split == "query").sum())
        print(f"{root}: {n_q} map + {n_q} query frames, {len(seq.boxes)} pasted objects on "
              f"{len(np.unique(seq.box_frame))} query frames ({len(pieces)} cut-outs)")  # fmt: skip
    if args.sheet is not None:
        print(contact_sheet(args.out / "val", args.sheet))


if __name__ == "__main__":
    main()
