"""Kernel benchmarks: our jitted kernels vs their peers, side by side in one process (issue 3).

Run from the repository root (full size: about 15-18 minutes on a quiet 2-core CPU, most of it
the peers and the 2.6-TFLOP farthest-point case; ``--quick``: about a minute)::

    .venv/bin/python -m experiments.bench_ops [--quick] [--quick-cases nbnn,memory] [--repeats 5]
        [--cases nbnn,mnn,memory,svm256,svm1731,ransac,far] [--out bench_ops.json]

Cases (peer, target speedup = peer_s / ours_s):

* ``nbnn``: 64 frame pairs of 713×512 LCF grids, ``nbnn_distances`` vs a Python loop of
  ``scipy cdist(q, k, "cityblock").min(1).sum()`` in float64 (target ≥ 3×).
* ``mnn``: 200 successive pairs of 1,500 uint8 SIFT descriptors, ``mutual_nn_batch`` vs a loop of
  ``cv2.BFMatcher(cv2.NORM_L2, crossCheck=True).match`` on float32 copies (target ≥ 2×).
* ``far``: farthest points, 50,000×128 queries against 200,000×128 points, vs faiss-cpu
  ``IndexFlatIP`` on the augmented vectors ``[s, |s|²]`` / ``[−2q, 1]`` (2 threads, target ≥ 1×)
  and vs a blocked NumPy brute force (second row).
* ``memory``: place-memory k-NN (k = 1), 109 query images × 3,000 SIFT-like features (padded to
  3,072) × 128, each against its own place's memory of 14,000 rows (30 places, queries
  round-robin; unit-L2 float32), ``knn_distances`` vs faiss-cpu ``IndexFlatL2`` built per place
  and searched with that place's queries (2 threads, target ≥ 1×).
* ``svm256`` / ``svm1731``: the SVM-bank rows from :mod:`experiments.tuning.bench_svm` (another module;
  skipped with a message if it cannot be imported): ours is the threaded bank, the bank sharded
  over one CPU device per core (the process gets them before JAX starts) beside it in the same
  rounds.
* ``ransac``: the batched RANSAC rows of :mod:`experiments.bench_ransac` (its ``run(quick)``;
  skipped with a message if that module is missing), ours vs OpenCV's loop.

Every row also records the UTC time, the 1-minute load average before and after it (the CPU is
shared: a figure is only as good as the load beside it); the run prints the date, the CPU model,
the device count and the matmul rate first.

Timing: median of 5 runs after a warm-up, ``block_until_ready`` before the clock stops (the slow
NumPy farthest-point peer runs once, without warm-up: noted in its row). The SVM rows, whose
speedups sit near their target, interleave ours and the peer in 5 rounds instead
(``benchutil.time_interleaved``), so a drift of this VM's speed reaches both sides alike.
``floor_s`` is the
case's FLOPs divided by the measured float32 matmul rate (``benchutil.matmul_gflops``); for L1
NBNN, which has no matmul, the FLOPs are 3 per (query cell, key cell, channel): sub, abs, add.
``agree``/``max_rel_err``: NBNN distances within 1e-5 relative; mutual NN identical match sets
(``max_rel_err`` = fraction of pairs whose sets differ); farthest points: the chosen points'
distances within 1e-5 relative; place memory: the nearest squared distances within 1e-5 of
faiss's (both are float32 expansions, ~1e-4 relative at near-neighbour distances). Peak RSS
(``resource``) is printed after every case; the largest case (farthest points) runs last by
default.
"""

from __future__ import annotations

import argparse
import datetime
import importlib.util
import inspect
import json
import os
import sys
from pathlib import Path

import numpy as np

if __package__ in (None, ""):  # run as a script: make ``experiments`` importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from experiments.benchutil import matmul_gflops, peak_rss_mb, time_median  # noqa: E402
from placechange_jax.ops import (  # noqa: E402
    farthest_points,
    knn_distances,
    mutual_nn_batch,
    nbnn_distances,
)
from placechange_jax.outputs.provenance import cpu_id, cpu_model, cpu_text  # noqa: E402
from placechange_jax.runtime.shard import one_cpu_device_per_core  # noqa: E402

ALL_CASES = ("nbnn", "mnn", "memory", "svm256", "svm1731", "ransac", "far")
REPEATS = 5


def _row(case, ours_s, peer, peer_s, agree, max_rel_err, flops, gflops, notes) -> dict:
    return {
        "case": case,
        "ours_s": float(ours_s),
        "peer": peer,
        "peer_s": float(peer_s),
        "speedup": float(peer_s / ours_s),
        "agree": bool(agree),
        "max_rel_err": float(max_rel_err),
        "floor_s": float(flops / (gflops * 1e9)),
        "notes": notes,
    }


# ----------------------------------------------------------------------------- NBNN


def case_nbnn(quick: bool, gflops: float) -> list[dict]:
    """64 pairs of 713×512 LCF grids (quick: 8 pairs of 200×512)."""
    from scipy.spatial.distance import cdist

    b, g, c = (8, 200, 512) if quick else (64, 713, 512)
    rng = np.random.default_rng(0)
    # LCF-like: non-negative (post-ReLU), sparse-ish activations.
    q = np.maximum(rng.standard_normal((b, g, c), np.float32), 0.0)
    k = np.maximum(rng.standard_normal((b, g, c), np.float32), 0.0)
    qj, kj = jnp.asarray(q), jnp.asarray(k)
    ours = lambda: nbnn_distances(qj, kj)
    ours_s = time_median(ours, repeats=REPEATS)
    got = np.asarray(ours(), np.float64)

    q64, k64 = q.astype(np.float64), k.astype(np.float64)
    peer = lambda: [cdist(q64[i], k64[i], "cityblock").min(1).sum() for i in range(b)]
    peer_s = time_median(peer, repeats=REPEATS)
    want = np.asarray(peer())
    rel = np.abs(got - want) / np.abs(want)
    flops = 3.0 * b * g * g * c
    notes = (
        f"B={b} grid {g}x{c} float32 (peer float64); floor counts 3 flops (sub, abs, add) per "
        f"cell pair and channel; peak RSS so far {peak_rss_mb():.0f} MiB"
    )
    peer_name = "scipy cdist(cityblock).min(1).sum() loop, float64"
    return [
        _row(
            f"nbnn_{b}x{g}x{c}",
            ours_s,
            peer_name,
            peer_s,
            rel.max() < 1e-5,
            rel.max(),
            flops,
            gflops,
            notes,
        )
    ]


# ----------------------------------------------------------------------------- mutual NN


def _sift_like_frames(f: int, n: int, rng: np.random.Generator) -> np.ndarray:
    """(f, n, 128) uint8: each frame a noisy permutation of the previous one, 20 % fresh rows."""
    frames = [rng.integers(0, 120, (n, 128))]
    for _ in range(f - 1):
        nxt = frames[-1][rng.permutation(n)] + rng.integers(-8, 9, (n, 128))
        fresh = rng.random(n) < 0.2
        nxt[fresh] = rng.integers(0, 120, (int(fresh.sum()), 128))
        frames.append(np.clip(nxt, 0, 255))
    return np.stack(frames).astype(np.uint8)


def case_mnn(quick: bool, gflops: float) -> list[dict]:
    """200 successive pairs of 1,500 SIFT each (quick: 20 pairs of 500)."""
    import cv2

    pairs, n = (20, 500) if quick else (200, 1500)
    frames = _sift_like_frames(pairs + 1, n, np.random.default_rng(1))
    a, b = jnp.asarray(frames[:-1]), jnp.asarray(frames[1:])  # (P, N, 128) successive pairs
    ours = lambda: mutual_nn_batch(a, b)
    ours_s = time_median(ours, repeats=REPEATS)
    got = np.asarray(ours())

    ff = frames.astype(np.float32)  # BFMatcher wants float32 descriptors
    bf = cv2.BFMatcher(cv2.NORM_L2, crossCheck=True)
    peer = lambda: [bf.match(ff[i], ff[i + 1]) for i in range(pairs)]
    peer_s = time_median(peer, repeats=REPEATS)
    matches = peer()
    differ = 0
    for i, ms in enumerate(matches):
        want = {(m.queryIdx, m.trainIdx) for m in ms}
        have = {(j, int(t)) for j, t in enumerate(got[i]) if t >= 0}
        differ += want != have
    flops = 2.0 * pairs * n * n * 128
    notes = (
        f"{pairs} pairs x {n} uint8 SIFT-like (noisy permutations, 20 % fresh); "
        f"{(got >= 0).sum() / pairs:.0f} matches/pair; {differ} pairs with different match sets; "
        f"peak RSS so far {peak_rss_mb():.0f} MiB"
    )
    peer_name = "cv2.BFMatcher(NORM_L2, crossCheck=True) loop, float32"
    return [
        _row(
            f"mutual_nn_{pairs}x{n}x128",
            ours_s,
            peer_name,
            peer_s,
            differ == 0,
            differ / pairs,
            flops,
            gflops,
            notes,
        )
    ]


# ----------------------------------------------------------------------------- farthest points


def _faiss_farthest(q: np.ndarray, s: np.ndarray) -> np.ndarray:
    """faiss brute force: max inner product of [−2q, 1] with [s, |s|²] = argmax |q − s|²."""
    import faiss

    index = faiss.IndexFlatIP(s.shape[1] + 1)
    index.add(np.hstack([s, (s * s).sum(1, keepdims=True)]))
    _, idx = index.search(np.hstack([-2.0 * q, np.ones((len(q), 1), np.float32)]), 1)
    return idx[:, 0]


def _numpy_farthest(q: np.ndarray, s: np.ndarray, block: int = 2048) -> np.ndarray:
    """Blocked NumPy brute force in float32: argmax_s (|s|² − 2 q·s), ``block`` queries at a time."""
    ns = (s * s).sum(1)
    out = np.empty(len(q), np.int64)
    for i in range(0, len(q), block):
        out[i : i + block] = (ns[None, :] - 2.0 * (q[i : i + block] @ s.T)).argmax(1)
    return out


def _sq_dists(q: np.ndarray, s: np.ndarray, idx: np.ndarray) -> np.ndarray:
    return ((q.astype(np.float64) - s[idx].astype(np.float64)) ** 2).sum(1)


def case_far(quick: bool, gflops: float) -> list[dict]:
    """50,000×128 queries against 200,000×128 points (quick: 2,000 × 8,000)."""
    import faiss

    faiss.omp_set_num_threads(2)
    nq, ns = (2000, 8000) if quick else (50_000, 200_000)
    rng = np.random.default_rng(2)
    q = rng.random((nq, 128), np.float32)
    s = rng.random((ns, 128), np.float32)
    qj, sj = jnp.asarray(q), jnp.asarray(s)
    ours = lambda: farthest_points(qj, sj)
    ours_s = time_median(ours, repeats=REPEATS)
    got = np.asarray(ours())
    d_ours = _sq_dists(q, s, got)
    flops = 2.0 * nq * ns * 128

    faiss_s = time_median(lambda: _faiss_farthest(q, s), repeats=REPEATS)
    d_faiss = _sq_dists(q, s, _faiss_farthest(q, s))
    rel_f = np.abs(np.sqrt(d_ours) - np.sqrt(d_faiss)) / np.sqrt(d_faiss)
    rss = peak_rss_mb()
    rows = [
        _row(
            f"farthest_{nq}x{ns}x128",
            ours_s,
            "faiss-cpu IndexFlatIP [s,|s|²]·[-2q,1], 2 threads",
            faiss_s,
            rel_f.max() < 1e-5,
            rel_f.max(),
            flops,
            gflops,
            f"same index on {np.mean(got == _faiss_farthest(q, s)):.5f} of queries; "
            f"peak RSS so far {rss:.0f} MiB",
        )
    ]
    np_repeats, np_warmup = (REPEATS, 1) if quick else (1, 0)
    numpy_s = time_median(lambda: _numpy_farthest(q, s), repeats=np_repeats, warmup=np_warmup)
    d_np = _sq_dists(q, s, _numpy_farthest(q, s)) if quick else None
    if d_np is None:  # full size: score agreement on a sample (another full pass costs ~minutes)
        sub = rng.choice(nq, 2000, replace=False)
        d_np = _sq_dists(q[sub], s, _numpy_farthest(q[sub], s))
        d_cmp = d_ours[sub]
    else:
        d_cmp = d_ours
    rel_n = np.abs(np.sqrt(d_cmp) - np.sqrt(d_np)) / np.sqrt(d_np)
    rows.append(
        _row(
            f"farthest_{nq}x{ns}x128_vs_numpy",
            ours_s,
            "NumPy blocked brute force (2048-query blocks), float32",
            numpy_s,
            rel_n.max() < 1e-5,
            rel_n.max(),
            flops,
            gflops,
            f"peer timed {np_repeats}x after {np_warmup} warm-up; agreement on "
            f"{len(d_np)} queries; peak RSS so far {peak_rss_mb():.0f} MiB",
        )
    )
    return rows


# ----------------------------------------------------------------------------- place memory


def _unit_rows(x: np.ndarray) -> np.ndarray:
    """uint8 descriptors -> float32 scaled to unit L2 along the last axis."""
    x = x.astype(np.float32)
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)


def _memory_data(places: int, m: int, n_q: int, f: int, f_pad: int, rng: np.random.Generator):
    """Place memories, queries near their place's memory, and each query's row list.

    Memories are successive ``_sift_like_frames`` (noisy permutations, 20 % fresh rows), so the
    places differ. Query ``i`` belongs to place ``i % places``: ``f`` of that memory's rows,
    re-noised the same way (±8 per entry, 20 % fresh), padded to ``f_pad``.

    Returns:
      ``(memory (places·m, 128), q (n_q, f_pad, 128), q_mask (n_q, f_pad), rows (n_q, m),
      place (n_q,))``, float32 unit-L2 rows.
    """
    mem_u8 = _sift_like_frames(places, m, rng)  # (P, m, 128) uint8
    place = np.arange(n_q) % places
    q = np.zeros((n_q, f_pad, 128), np.float32)
    for i, p in enumerate(place):
        x = mem_u8[p][rng.choice(m, f, replace=False)].astype(np.int64)
        x += rng.integers(-8, 9, x.shape)
        fresh = rng.random(f) < 0.2
        x[fresh] = rng.integers(0, 120, (int(fresh.sum()), 128))
        q[i, :f] = _unit_rows(np.clip(x, 0, 255).astype(np.uint8))
    q_mask = np.zeros((n_q, f_pad), bool)
    q_mask[:, :f] = True
    rows = (place[:, None] * m + np.arange(m)[None, :]).astype(np.int32)
    return _unit_rows(mem_u8.reshape(-1, 128)), q, q_mask, rows, place


def _faiss_memory(memory: np.ndarray, per_place: list, m: int) -> list[np.ndarray]:
    """faiss exact k = 1 per place: an ``IndexFlatL2`` of its rows, searched with its queries."""
    import faiss

    out = []
    for p, qp in enumerate(per_place):
        index = faiss.IndexFlatL2(memory.shape[1])
        index.add(memory[p * m : (p + 1) * m])
        d2, _ = index.search(qp, 1)
        out.append(np.sqrt(np.maximum(d2[:, 0], 0.0)))
    return out


def case_memory(quick: bool, gflops: float) -> list[dict]:
    """109 queries × 3,000 (padded 3,072) × 128 vs 30 memories of 14,000 (quick: 12 × 1,000
    (1,024) vs 4 memories of 3,000), k = 1."""
    import faiss

    faiss.omp_set_num_threads(2)
    places, m, n_q, f, f_pad = (4, 3000, 12, 1000, 1024) if quick else (30, 14_000, 109, 3000, 3072)
    rng = np.random.default_rng(3)
    memory, q, q_mask, rows, place = _memory_data(places, m, n_q, f, f_pad, rng)
    args = tuple(map(jnp.asarray, (q, q_mask, memory, rows, np.ones(rows.shape, bool))))
    ours = lambda: knn_distances(*args, k=1)
    ours_s = time_median(ours, repeats=REPEATS)
    got = np.asarray(ours())
    flops = 2.0 * n_q * f * m * 128

    # The peer gets each place's valid query features laid out contiguously, outside the clock.
    sel = [np.flatnonzero(place == p) for p in range(places)]
    per_place = [np.ascontiguousarray(q[s_, :f].reshape(-1, 128)) for s_ in sel]
    faiss_s = time_median(lambda: _faiss_memory(memory, per_place, m), repeats=REPEATS)
    want = np.zeros((n_q, f), np.float64)
    for s_, d in zip(sel, _faiss_memory(memory, per_place, m), strict=True):
        want[s_] = d.reshape(len(s_), f)
    have = got[:, :f].astype(np.float64)
    rel = np.abs(have - want) / want
    # Both sides' distances against float64 exact ones on a sample of 2 queries' features.
    exact = np.stack([np.sqrt(_min_sq_dists(q[i, :f], memory[rows[i]])) for i in range(2)])
    err_ours, err_faiss = (np.abs(x[:2] - exact) / exact for x in (have, want))
    d2_gap = np.abs(have**2 - want**2).max()
    notes = (
        f"{n_q} queries x {f} valid (padded {f_pad}) x 128 unit-L2 float32, {places} places x "
        f"{m} rows; ours also scores the {f_pad - f} padded rows; faiss builds each index inside "
        f"the clock; agree: squared distances within 1e-5 of faiss's (max gap {d2_gap:.1e}); "
        f"max rel err vs float64 on 2 queries: ours {err_ours.max():.1e}, faiss "
        f"{err_faiss.max():.1e} (the float32 expansion at near-neighbour distances); padded "
        f"features 0: {bool((got[:, f:] == 0).all())}; peak RSS so far {peak_rss_mb():.0f} MiB"
    )
    return [
        _row(
            f"memory_knn1_{n_q}x{f}x{m}x128",
            ours_s,
            "faiss-cpu IndexFlatL2 per place, k=1, 2 threads",
            faiss_s,
            d2_gap < 1e-5,
            rel.max(),
            flops,
            gflops,
            notes,
        )
    ]


def _min_sq_dists(q: np.ndarray, s: np.ndarray, block: int = 512) -> np.ndarray:
    """float64 exact ``min_s |q − s|²`` per query row, ``block`` rows at a time."""
    q64, s64 = q.astype(np.float64), s.astype(np.float64)
    ns = (s64 * s64).sum(1)
    out = np.empty(len(q))
    for i in range(0, len(q), block):
        qb = q64[i : i + block]
        d = (qb * qb).sum(1)[:, None] - 2.0 * qb @ s64.T + ns[None, :]
        out[i : i + block] = np.maximum(d.min(1), 0.0)
    return out


# ----------------------------------------------------------------------------- SVM (bench_svm)


def _svm_case(name: str):
    def run(quick: bool, gflops: float) -> list[dict]:
        try:
            from experiments.tuning import bench_svm
        except Exception as e:  # noqa: BLE001 - another module; report, do not fail the table
            print(
                f"[bench_ops] {name}: experiments.tuning.bench_svm not importable ({e!r}): skipped"
            )
            return []
        fn = getattr(bench_svm, f"case_{name[:3]}_{name[3:]}", None)
        if fn is None:
            print(
                f"[bench_ops] {name}: experiments.tuning.bench_svm has no case_{name[:3]}_{name[3:]}: skipped"
            )
            return []
        params = inspect.signature(fn).parameters
        kwargs = {"repeats": REPEATS} if "repeats" in params else {}
        row = fn(quick, **kwargs) if params else fn()
        return [row]

    return run


# ----------------------------------------------------------------------------- RANSAC


def case_ransac(quick: bool, gflops: float) -> list[dict]:
    """The rows of :mod:`experiments.bench_ransac` (batched RANSAC vs OpenCV's loop)."""
    try:
        from experiments import bench_ransac
    except Exception as e:  # noqa: BLE001 - another module; report, do not fail the table
        print(f"[bench_ops] ransac: experiments.bench_ransac not importable ({e!r}): skipped")
        return []
    rows = []
    for r in bench_ransac.run(quick)["rows"]:
        notes = (f"{r['pairs']} pairs x {r['matches']} matches, {r['outliers']:.0%} outliers, "
                 f"{r['hypotheses']} hypotheses; agree = share of matches classified alike; "
                 f"true inliers found ours {r['ours_true']:.3f} / OpenCV {r['peer_true']:.3f}")  # fmt: skip
        row = _row(f"ransac_{r['case']}", r["ours_s"], r["peer"], r["peer_s"], r["agree"] >= 0.95,
                   1.0 - r["agree"], 0.0, gflops, notes)  # fmt: skip
        rows.append(row)
    return rows


CASES = {
    "nbnn": case_nbnn,
    "mnn": case_mnn,
    "far": case_far,
    "memory": case_memory,
    "svm256": _svm_case("svm256"),
    "svm1731": _svm_case("svm1731"),
    "ransac": case_ransac,
}
# The peer each case imports (the ``bench`` extra: ``pip install -e ".[bench]"``), checked before
# the first case runs, so a missing one is one line, not a traceback minutes into the run.
PEERS = {"nbnn": "scipy", "mnn": "cv2", "far": "faiss", "memory": "faiss", "svm256": "sklearn",
         "svm1731": "sklearn", "ransac": "cv2"}  # fmt: skip


def missing_peers(names: list[str]) -> list[str]:
    """``"case (module)"`` for each case in ``names`` whose peer module is not installed."""
    return [f"{n} ({PEERS[n]})" for n in names if importlib.util.find_spec(PEERS[n]) is None]


def markdown_table(rows: list[dict]) -> str:
    head = "| case | ours_s | peer | peer_s | speedup | agree | max_rel_err | floor_s | load |"
    lines = [head, "|---|---:|---|---:|---:|---|---:|---:|---|"]
    for r in rows:
        peer = r["peer"].replace("|", "\\|")  # a pipe in a cell would end it
        load = r.get("load_avg")
        load = f"{load[0]:.1f}–{load[1]:.1f}" if load else ""
        lines.append(
            f"| {r['case']} | {r['ours_s']:.3f} | {peer} | {r['peer_s']:.3f} | "
            f"{r['speedup']:.2f}x | {r['agree']} | {r['max_rel_err']:.2e} | {r['floor_s']:.3f} | "
            f"{load} |"
        )
    return "\n".join(lines)


def machine() -> dict:
    """Date, CPU (its model name and, to tell hosts of one name apart, family, model number and
    L2), cores and JAX devices of this run (the header of its table)."""
    ident = cpu_id()
    return {
        "date_utc": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M"),
        "cpu": cpu_model() or "unknown CPU",
        "cpu_id": ident,
        "cores": len(os.sched_getaffinity(0))
        if hasattr(os, "sched_getaffinity")
        else os.cpu_count(),
        "devices": f"{jax.device_count()} x {jax.devices()[0].platform}",
        "jax": jax.__version__,
    }


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default=",".join(ALL_CASES), help=f"comma list of {','.join(CASES)}")
    ap.add_argument("--quick", action="store_true", help="small sizes (smoke run, about a minute)")
    ap.add_argument(
        "--quick-cases",
        default="",
        help="comma list of cases run at their quick size (the others full size)",
    )
    ap.add_argument("--repeats", type=int, default=REPEATS,
                    help="timed runs per side (median; the SVM rows: interleaved rounds)")  # fmt: skip
    ap.add_argument("--out", default="bench_ops.json", help="json output path")
    args = ap.parse_args(argv)
    names = [c.strip() for c in args.cases.split(",") if c.strip()]
    unknown = [c for c in names if c not in CASES]
    if unknown:
        ap.error(f"--cases: unknown case(s) {unknown}; choose from {sorted(CASES)}")
    if missing := missing_peers(names):
        ap.error(f"no peer for {', '.join(missing)}: pip install -e '.[bench]', or leave them "
                 "out of --cases")  # fmt: skip

    globals()["REPEATS"] = max(1, args.repeats)  # read by every case
    one_cpu_device_per_core()  # before JAX starts: the SVM rows' sharded bank, a device per core
    gflops = matmul_gflops()
    head = {**machine(), "matmul_gflops": round(gflops, 1), "load_avg": os.getloadavg()}
    print(f"[bench_ops] {json.dumps(head)}", flush=True)
    rows: list[dict] = []
    for name in names:
        load0, t0 = os.getloadavg()[0], datetime.datetime.now(datetime.UTC)
        quick = args.quick or name in args.quick_cases.split(",")
        new = CASES[name](quick, gflops)
        for r in new:
            r["utc"] = t0.strftime("%H:%M")
            r["load_avg"] = [load0, os.getloadavg()[0]]  # 1-minute load before / after the case
            r["size"] = "quick" if quick else "full"
            print(json.dumps(r), flush=True)
        rows += new
        _write(args.out, head, rows)  # after every case: a later failure loses none of them
        print(f"[bench_ops] after {name}: peak RSS {peak_rss_mb():.0f} MiB", flush=True)

    print()
    cpu = cpu_text({"model": head["cpu"], "cores": head["cores"], **head["cpu_id"]})
    print(f"{head['date_utc']} UTC, {cpu} ({head['devices']}), matmul {gflops:.1f} GFLOP/s")
    print(markdown_table(rows))
    print(f"\npeak RSS of the whole run: {peak_rss_mb():.0f} MiB; matmul rate {gflops:.1f} GFLOP/s")
    print(f"[bench_ops] wrote {args.out}")  # after the last case, above
    return rows


def _write(path: str, head: dict, rows: list[dict]) -> None:
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"machine": head, "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
