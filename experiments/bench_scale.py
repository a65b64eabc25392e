"""Paper scale after extraction: time and peak memory of every stage at 1/8 … full Malaga size.

    python -m experiments.bench_scale [--fractions 0.125,0.25,0.5,1] [--out DIR]
    python -m experiments.bench_scale --coreset [--fractions 1]   # the k-centre build alone, ~5 min

The paper's largest map (Malaga #10) has 17,310 frames and ~26 M SIFT descriptors. Rendering and
extracting that many frames takes hours here, so the feature arrays are synthesised from the
default synthetic city (city 0, 360 frames, its cached real SIFT): frame j of an N-frame map
takes ``--features-per-frame`` rows sampled from source frame ``floor(j · 360 / N)``, its pose is
the source trajectory interpolated at that point and its change boxes are the source frame's —
the city's own structure (two laps, loop-closing queries, revisits) at Malaga's density. The
arrays are written as uint8 CSR files and memory-mapped, as the pipeline reads its cache.

Each size runs in a fresh process through the pipeline's own stage functions with the paper's
configuration on 10-frame places (1,731 places at full size, the heaviest bank): successive-frame
matching, UPD (appearance cue at the paper's density, and the 10-frame baseline the banks use),
nuisance mining (farthest point in a ``nuisance.max_experience`` sample; the default's unmatched
positives too), both banks, the 109 queries. Printed per stage: seconds, peak RSS (mapped
feature pages included) and peak anonymous memory; then each stage's growth exponent (least
squares of log time on log frames). Writes ``bench_scale.json`` / ``.md`` into ``--out``.

``--coreset`` times only the place memory's k-centre build (``anomaly.coreset=0.1`` with the
self-novelty off, the pipeline's own ``build_place_memory`` on the 10-frame places) both ways the
pipeline has, in one process with one CPU device per core: ``compute.shard=off`` (each chunk's
places in one slice per core, a thread each: ``runtime.spread.thread_place_slices``; what a
plain ``placechange`` run does) and ``compute.shard=on`` (each chunk's places sharded over the
devices: ``runtime.shard.shard_places``); checks that both pick the same rows and writes
``bench_scale_coreset.json`` into ``--out``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

MALAGA_FRAMES = 17_310
STAGES = ("matching", "upd_appearance", "upd_baseline", "mining_farthest", "mining_unmatched",
          "nuisance_bank", "anomaly_sets", "anomaly_bank", "queries",
          "memory_build_c100", "memory_queries_c100", "memory_build_c10", "memory_queries_c10")  # fmt: skip
MEMORY_CORESETS = {"c100": 1.0, "c10": 0.1}  # the place memory's rows kept: all, a k-centre 10 %


# ----------------------------------------------------------------------------- memory


def _status(field: str) -> int:
    """A ``/proc/self/status`` memory field in bytes."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) * 1024
    return 0


class StageMeter:
    """Wall time, peak RSS (VmHWM, reset per stage) and sampled peak anonymous RSS of a stage."""

    def __init__(self) -> None:
        self.rows: dict[str, dict] = {}

    def __call__(self, name: str, fn):
        try:  # "5" resets the peak RSS counter (Linux >= 4.0)
            Path("/proc/self/clear_refs").write_text("5")
        except OSError:
            pass
        peak_anon, stop = [_status("RssAnon")], threading.Event()

        def sample() -> None:
            while not stop.wait(0.02):
                peak_anon[0] = max(peak_anon[0], _status("RssAnon"))

        thread = threading.Thread(target=sample, daemon=True)
        thread.start()
        t0 = time.perf_counter()
        out = fn()
        seconds = time.perf_counter() - t0
        stop.set()
        thread.join()
        self.rows[name] = {
            "seconds": round(seconds, 3),
            "peak_rss_mib": round(_status("VmHWM") / 2**20, 1),
            "peak_anon_mib": round(max(peak_anon[0], _status("RssAnon")) / 2**20, 1),
        }
        print(f"  {name:18s} {seconds:8.1f} s  {self.rows[name]['peak_rss_mib']:8.0f} MiB",
              flush=True)  # fmt: skip
        return out


# ----------------------------------------------------------------------------- arrays


def _source(root: str | None):
    """The default city 0 (map and experience sequences), its SIFT and LCF grids."""
    from placechange_jax.config import paper_config
    from placechange_jax.data import load_dataset
    from placechange_jax.features import extract_lcf, extract_sift

    # The paper's configuration (experiment=paper), its paths resolved as `placechange` would.
    cfg = paper_config() if root is None else paper_config(**{
        "paths.root": root, "paths.data_dir": f"{root}/data", "paths.cache_dir": f"{root}/features"
    })  # fmt: skip
    seq, exp = load_dataset(cfg.dataset, cfg.paths, workers=2)
    sift = extract_sift(seq, cfg.features, cfg.paths.cache_dir)
    exp_sift = extract_sift(exp, cfg.features, cfg.paths.cache_dir)
    lcf = extract_lcf(seq, cfg.features, cfg.paths.cache_dir)
    return cfg, seq, sift, exp_sift, lcf


def synthesise(n_frames: int, per_frame: int, src, workdir: Path):
    """An ``n_frames`` map resampled from the source city, written as memory-mapped arrays."""
    from placechange_jax.data.sequence import Sequence
    from placechange_jax.features.store import LCFGrid, SiftFeatures

    _, seq, sift, _, lcf = src
    n_src = len(seq)
    source = np.minimum((np.arange(n_frames) * n_src) // n_frames, n_src - 1)
    rng = np.random.default_rng(n_frames)
    f = n_frames * per_frame
    desc = np.lib.format.open_memmap(workdir / "descriptors.npy", "w+", np.uint8, (f, 128))
    kp = np.lib.format.open_memmap(workdir / "keypoints.npy", "w+", np.float32, (f, 5))
    counts = sift.counts()
    block = 512
    for s in range(0, n_frames, block):
        fr = source[s : s + block]
        pick = rng.integers(0, np.maximum(counts[fr], 1)[:, None], (len(fr), per_frame))
        rows = (sift.offsets[fr][:, None] + pick).reshape(-1)
        lo, hi = s * per_frame, (s + len(fr)) * per_frame
        desc[lo:hi] = sift.descriptors[rows]
        kp[lo:hi] = sift.keypoints[rows]
    desc.flush(), kp.flush()
    offsets = np.arange(n_frames + 1, dtype=np.int64) * per_frame
    del desc, kp
    big = SiftFeatures(
        np.load(workdir / "descriptors.npy", mmap_mode="r"),
        np.load(workdir / "keypoints.npy", mmap_mode="r"), offsets, sift.extractor,
    )  # fmt: skip
    at = np.arange(n_frames) * (n_src - 1) / max(n_frames - 1, 1)
    xy = np.stack([np.interp(at, np.arange(n_src), seq.xy[:, k]) for k in range(2)], 1)
    # change boxes: every frame those of its source frame
    hits = [np.flatnonzero(seq.box_frame == s) for s in source]
    box_frame = np.concatenate([np.full(len(h), j) for j, h in enumerate(hits)]).astype(np.int64)
    boxes = seq.boxes[np.concatenate(hits).astype(np.int64)]
    big_seq = Sequence(
        root=seq.root, images=tuple(seq.images[s] for s in source), t=np.arange(n_frames, dtype=float),
        xy=xy, box_frame=box_frame, boxes=boxes, name=f"scale-{n_frames}",
    )  # fmt: skip
    grid = np.lib.format.open_memmap(
        workdir / "grid.npy", "w+", lcf.grid.dtype, (n_frames, *lcf.grid.shape[1:])
    )
    for s in range(0, n_frames, block):
        grid[s : s + block] = np.asarray(lcf.grid)[source[s : s + block]]
    grid.flush()
    del grid
    big_lcf = LCFGrid(np.load(workdir / "grid.npy", mmap_mode="r"), lcf.grid_shape, lcf.extractor)
    return big_seq, big, big_lcf


# ----------------------------------------------------------------------------- one size


def run_one(fraction: float, per_frame: int, root: str | None) -> dict:
    import jax

    from placechange_jax import pipeline as P
    from placechange_jax.config import replace
    from placechange_jax.data.queries import select_queries
    from placechange_jax.places import make_places
    from placechange_jax.predictors import sets as S

    src = _source(root)
    n = round(MALAGA_FRAMES * fraction)
    meter = StageMeter()
    with tempfile.TemporaryDirectory(prefix="bench_scale_") as tmp:
        work = Path(tmp)
        t0 = time.perf_counter()
        seq, sift, lcf = synthesise(n, per_frame, src, work)
        synth_s = time.perf_counter() - t0
        print(f"{n} frames, {sift.n_features:,} descriptors ({synth_s:.0f} s to synthesise)",
              flush=True)  # fmt: skip
        base = src[0]
        cfg = replace(base, **{"paths.cache_dir": str(work / "cache"), "experiment.figures": False})
        map_frames = np.arange(n)
        queries = select_queries(seq, n_queries=109, seed=0)
        inputs = P.Inputs(seq, seq, queries, map_frames)
        feats = P.Features(sift, src[3], lcf)
        key = jax.random.key(0)
        family = P.make_family(cfg.classifier)

        matched = meter("matching", lambda: P.cached_matches(seq, sift, map_frames, cfg))
        upd = meter("upd_appearance", lambda: make_places(cfg.upd, n, seq.xy, lcf.grid))
        base_upd = replace(cfg.upd, name="baseline", chunk=10)
        table, info = meter("upd_baseline", lambda: make_places(base_upd, n, seq.xy))
        of_frame = table.place.astype(np.int64)
        places = P.Places(table, info, of_frame)
        n_ = cfg.nuisance
        exp_rows = S.experience_rows(len(src[3].descriptors), n_.max_experience, seed=0)
        experience = np.asarray(src[3].descriptors[exp_rows])
        common = dict(max_negatives=n_.max_negatives, scaling=cfg.classifier.scaling, seed=0)
        nsets, npool = meter("mining_farthest", lambda: S.nuisance_sets(
            sift.descriptors, sift.offsets, of_frame, table.n_places, matched, experience,
            positives="farthest_experience", **common))  # fmt: skip
        meter("mining_unmatched", lambda: S.nuisance_sets(
            sift.descriptors, sift.offsets, of_frame, table.n_places, matched, None,
            positives="unmatched", **common))  # fmt: skip
        nbank = meter("nuisance_bank", lambda: P.train_sets(
            family, npool, nsets, cfg.classifier, jax.random.fold_in(key, 1), "nuisance"))  # fmt: skip
        d, c = cfg.dataset, cfg.classifier
        asets, apool = meter("anomaly_sets", lambda: S.anomaly_sets(
            sift.descriptors, sift.offsets, of_frame, table.n_places, seq.xy, seq.travelled,
            max_points=c.max_points, ratio=cfg.anomaly.ratio, mining=cfg.anomaly.mining,
            max_ref_dist_m=d.max_ref_dist_m, min_travel_m=d.min_travel_m, scaling=c.scaling,
            seed=0, sampling=c.sampling))  # fmt: skip
        abank = meter("anomaly_bank", lambda: P.train_sets(
            family, apool, asets, c, jax.random.fold_in(key, 2), "anomaly"))  # fmt: skip
        stage = meter("queries", lambda: P.run_queries(
            cfg, family, inputs, feats, places, P.Banks(abank, nbank)))  # fmt: skip
        memories = {}
        for tag, share in MEMORY_CORESETS.items():  # the place memory in place of the SVM bank
            mcfg = replace(cfg, **{"anomaly.scorer": "memory", "anomaly.coreset": share})
            memory = meter(f"memory_build_{tag}", lambda c=mcfg: P.build_place_memory(
                c, inputs, feats, places))  # fmt: skip
            mstage = meter(f"memory_queries_{tag}", lambda c=mcfg, m=memory: P.run_queries(
                c, family, inputs, feats, places, P.Banks(None, nbank, m)))  # fmt: skip
            memories[tag] = {"coreset": share, "rows": int(memory.rows.shape[0]),
                             "bytes": memory.nbytes(),
                             "bytes_per_place": memory.nbytes() / max(memory.n_places, 1),
                             "mean_rank": float(mstage.result["metrics"]["mean_rank"])}  # fmt: skip
        return {
            "fraction": fraction, "frames": n, "descriptors": int(sift.n_features),
            "per_frame": per_frame, "places": int(table.n_places),
            "appearance_places": int(upd[0].n_places), "queries": len(queries.frames),
            "experience": len(experience), "synthesise_s": round(synth_s, 1),
            "mean_rank": float(stage.result["metrics"]["mean_rank"]), "memory": memories,
            "stages": meter.rows,
        }  # fmt: skip


def run_coreset(fraction: float, per_frame: int, root: str | None, share: float = 0.1) -> dict:
    """The k-centre memory build at one size: threaded (``compute.shard=off``) and sharded."""
    import os

    import jax

    from placechange_jax import pipeline as P
    from placechange_jax.config import replace
    from placechange_jax.data.queries import select_queries
    from placechange_jax.places import make_places

    src = _source(root)
    n = round(MALAGA_FRAMES * fraction)
    meter = StageMeter()
    with tempfile.TemporaryDirectory(prefix="bench_scale_") as tmp:
        work = Path(tmp)
        seq, sift, lcf = synthesise(n, per_frame, src, work)
        base = src[0]
        cfg = replace(base, **{"paths.cache_dir": str(work / "cache"), "experiment.figures": False,
                               "anomaly.scorer": "memory", "anomaly.coreset": share,
                               "anomaly.normalise": "none"})  # fmt: skip
        inputs = P.Inputs(seq, seq, select_queries(seq, n_queries=109, seed=0), np.arange(n))
        feats = P.Features(sift, src[3], lcf)
        base_upd = replace(cfg.upd, name="baseline", chunk=10)
        table, info = make_places(base_upd, n, seq.xy)
        places = P.Places(table, info, table.place.astype(np.int64))
        load, mems = {}, {}
        for tag, mode in (("threads", "off"), ("sharded", "on")):
            load[tag] = os.getloadavg()
            way = replace(cfg, **{"compute.shard": mode})
            mems[tag] = meter(f"coreset_{tag}", lambda w=way: P.build_place_memory(
                w, inputs, feats, places))  # fmt: skip
        rows = [m.rows for m in mems.values()]
        same = all(np.array_equal(rows[0], r) for r in rows[1:])
        return {
            "fraction": fraction, "frames": n, "places": int(table.n_places),
            "rows_kept": int(mems["threads"].rows.shape[0]), "coreset": share,
            "devices": jax.device_count(), "same_rows": same,
            "load_avg_before": load, "stages": meter.rows,
        }  # fmt: skip


# ----------------------------------------------------------------------------- table


def exponents(results: list[dict]) -> dict[str, float]:
    """Per stage, the slope of log(seconds) on log(frames) (least squares)."""
    frames = np.log([r["frames"] for r in results])
    out = {}
    for s in STAGES:
        t = np.log([max(r["stages"][s]["seconds"], 1e-3) for r in results])
        out[s] = float(np.polyfit(frames, t, 1)[0]) if len(results) > 1 else float("nan")
    return out


def markdown(results: list[dict], slopes: dict[str, float]) -> str:
    head = "| stage | " + " | ".join(f"{r['frames']:,} frames" for r in results) + " | exponent |"
    lines = [head, "|---" * (len(results) + 2) + "|"]
    for s in STAGES:
        cells = [f"{r['stages'][s]['seconds']:.1f} s / {r['stages'][s]['peak_rss_mib'] / 1024:.2f} GiB"
                 for r in results]  # fmt: skip
        lines.append(f"| {s} | " + " | ".join(cells) + f" | {slopes[s]:.2f} |")
    # the SVM product's stages; the memory rows are the alternative scorer, beside them
    total = [sum(v["seconds"] for k, v in r["stages"].items() if not k.startswith("memory_"))
             for r in results]  # fmt: skip
    peak = [max(v["peak_rss_mib"] for v in r["stages"].values()) / 1024 for r in results]
    lines.append("| **all stages** | " + " | ".join(
        f"**{t / 60:.1f} min / {p:.2f} GiB**" for t, p in zip(total, peak, strict=True)) + " | |")  # fmt: skip
    lines.append("")
    lines.append("Seconds / peak RSS (VmHWM, mapped feature pages included). Descriptors: "
                 + ", ".join(f"{r['descriptors']:,}" for r in results)
                 + f"; places {', '.join(str(r['places']) for r in results)}.")  # fmt: skip
    for tag in MEMORY_CORESETS:
        mem = [r["memory"][tag] for r in results if tag in r.get("memory", {})]
        if mem:
            lines.append(f"Place memory {tag} (coreset {mem[0]['coreset']:g}): "
                         + ", ".join(f"{m['bytes'] / 2**30:.2f} GiB ({m['bytes_per_place'] / 2**20:.2f} MiB"
                                     f" per place), mean rank {m['mean_rank']:.1f}" for m in mem)
                         + "; all stages exclude the memory rows.")  # fmt: skip
    lines.append("SVM pipeline mean rank: " + ", ".join(f"{r['mean_rank']:.1f}" for r in results)
                 + ".")  # fmt: skip
    return "\n".join(lines)


def cost_model(r: dict, *, max_negatives: int = 1024, max_points: int = 2048,
               place_chunk: int = 256, lcf_cells: int = 300, lcf_dim: int = 128) -> dict:  # fmt: skip
    """FLOPs and bytes of each stage for one size (``r``, a row of the results), docs/design.md §3.

    N frames, f features per frame (padded to the matcher's 512-multiple bucket), D = 128,
    E experience rows searched, P places, m negatives and n training points per place, Q queries.
    """
    n_frames, f, p, q, e = r["frames"], r["per_frame"], r["places"], r["queries"], r["experience"]
    d = 128
    fb = -(-f // 512) * 512
    feats = n_frames * f
    return {
        # one distance matmul per successive pair (the argmins are O(f²) more)
        "matching": {"flops": 2 * d * fb * fb * (n_frames - 1), "bytes": feats * d},
        # one L1 NBNN image-to-class distance (sub, abs, add per cell pair and channel) per frame
        "upd_appearance": {
            "flops": 3 * lcf_cells**2 * lcf_dim * n_frames,
            "bytes": n_frames * lcf_cells * lcf_dim * 2,
        },  # fmt: skip
        "mining_farthest": {"flops": 2 * d * p * max_negatives * e, "bytes": p * max_negatives * d},
        # the dual coordinate solver: two D-dot products per point per sweep (sweeps measured)
        "nuisance_bank": {
            "flops_per_sweep": 4 * d * p * 2 * max_negatives,
            "bytes": 13 * min(place_chunk, p) * 2 * max_negatives * d,
        },  # fmt: skip
        "anomaly_bank": {
            "flops_per_sweep": 4 * d * p * max_points,
            "bytes": 13 * min(place_chunk, p) * max_points * d,
        },  # fmt: skip
        "queries": {"flops": 2 * 2 * d * q * f, "bytes": q * f * d},
        # resident: mapped descriptors + keypoints + LCF grids, successor links, one place
        # chunk, ~0.5 GiB of JAX/XLA runtime
        "resident_bytes": feats * (d + 20)
        + feats * 8
        + n_frames * lcf_cells * lcf_dim * 2
        + 13 * min(place_chunk, p) * max_points * d
        + 2**29,
    }


def model_table(results: list[dict], gflops: float) -> str:
    """Predicted seconds (FLOPs at the measured matmul rate) against measured, per size."""
    lines = ["| stage | " + " | ".join(f"{r['frames']:,}: model / measured" for r in results)
             + " |", "|---" * (len(results) + 1) + "|"]  # fmt: skip
    for s in ("matching", "upd_appearance", "mining_farthest", "queries"):
        cells = []
        for r in results:
            m = cost_model(r)[s]
            cells.append(f"{m['flops'] / 1e9:,.0f} GFLOP → {m['flops'] / gflops / 1e9:.1f} s / "
                         f"{r['stages'][s]['seconds']:.1f} s")  # fmt: skip
        lines.append(f"| {s} | " + " | ".join(cells) + " |")
    cells = [f"{cost_model(r)['resident_bytes'] / 2**30:.2f} GiB / "
             f"{max(v['peak_rss_mib'] for v in r['stages'].values()) / 1024:.2f} GiB"
             for r in results]  # fmt: skip
    lines.append("| peak memory | " + " | ".join(cells) + " |")
    lines.append(f"\nModel seconds = FLOPs / {gflops:.0f} GFLOP/s (float32 matmul measured now).")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fractions", default="0.125,0.25,0.5,1")
    ap.add_argument("--features-per-frame", type=int, default=1500)
    ap.add_argument("--root", default=None, help="paths.root holding the default city's cache")
    ap.add_argument("--out", type=Path, default=Path("experiments/results"))
    ap.add_argument("--one", type=float, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--coreset", action="store_true",
                    help="only the k-centre memory build (anomaly.coreset=0.1), one device vs sharded")  # fmt: skip
    ap.add_argument("--model", type=Path, default=None,
                    help="bench_scale.json: print the cost model against its measurements")  # fmt: skip
    args = ap.parse_args()
    if args.model is not None:
        from experiments.benchutil import matmul_gflops

        results = json.loads(args.model.read_text())["results"]
        print(model_table(results, matmul_gflops()))
        return
    if args.coreset:
        from placechange_jax.runtime.shard import one_cpu_device_per_core

        one_cpu_device_per_core()  # before JAX starts
        rows = [run_coreset(float(f), args.features_per_frame, args.root)
                for f in args.fractions.split(",")]  # fmt: skip
        for r in rows:
            print(json.dumps(r), flush=True)
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "bench_scale_coreset.json").write_text(json.dumps(rows, indent=1))
        return
    if args.one is not None:  # child: one size, its JSON on the last line
        print(json.dumps(run_one(args.one, args.features_per_frame, args.root)))
        return
    results = []
    for f in map(float, args.fractions.split(",")):
        cmd = [sys.executable, "-m", "experiments.bench_scale", "--one", str(f),
               "--features-per-frame", str(args.features_per_frame)]  # fmt: skip
        if args.root:
            cmd += ["--root", args.root]
        proc = subprocess.run(cmd, stdout=subprocess.PIPE, text=True, check=True)
        print(proc.stdout.rsplit("\n", 2)[0], flush=True)
        results.append(json.loads(proc.stdout.strip().splitlines()[-1]))
    slopes = exponents(results)
    table = markdown(results, slopes)
    print(table)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench_scale.json").write_text(
        json.dumps({"results": results, "exponents": slopes}, indent=1)
    )
    (args.out / "bench_scale.md").write_text(table + "\n")


if __name__ == "__main__":
    main()
