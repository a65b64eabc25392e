"""placechange-report on fake run folders: pairing, bootstrap vs a loop, Wilcoxon vs scipy."""

from __future__ import annotations

import csv
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from placechange_jax.apps import report
from placechange_jax.errors import ReportError
from placechange_jax.evaluation import compare
from placechange_jax.outputs import sweep
from placechange_jax.outputs.sweep import SWEEP_PAGE
from placechange_jax.outputs.writers import QUERY_COLUMNS


def _write_run(d: Path, ranks: dict[int, int], *, seed=0, city="city-0", overrides=None,
               pixel_f1=None, ap=None, summary=None, share=None) -> Path:  # fmt: skip
    """A fake run folder: summary.json (with the keys of ``summary`` added), queries.csv and
    (optionally) .hydra/overrides.yaml."""
    d.mkdir(parents=True)
    summary = {"dataset": {"sequence": city}, "settings": {"seed": seed}, "pixel_f1": pixel_f1,
               **(summary or {})}  # fmt: skip
    (d / "summary.json").write_text(json.dumps(summary))
    with open(d / "queries.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=QUERY_COLUMNS)  # the columns the pipeline writes
        w.writeheader()
        for i, (frame, rank) in enumerate(ranks.items()):
            a = "" if ap is None else ap[i]
            n = "" if share is None else share[i]
            w.writerow({"frame": frame, "image": f"{frame}.png", "reference": 0, "place": 0,
                        "n_features": 50, "n_survivors": 40, "rank": rank,
                        "miss": int(rank == 41), "ap": a, "auroc": "", "pixel_f1": "",
                        "top10_nuisance_share": n})  # fmt: skip
    if overrides is not None:
        (d / ".hydra").mkdir()
        (d / ".hydra" / "overrides.yaml").write_text("".join(f"- {o}\n" for o in overrides))
    return d


def test_wilcoxon_vs_scipy():
    from scipy.stats import wilcoxon

    rng = np.random.default_rng(0)
    for trial in range(20):
        n = int(rng.integers(5, 60))
        d = rng.integers(-6, 7, size=n).astype(float)  # zeros and ties
        if trial % 3 == 0:
            d = rng.normal(size=n)
        if not d.any():
            continue
        want = wilcoxon(d, zero_method="wilcox", correction=False, method="approx").pvalue
        assert compare.wilcoxon_p(d) == pytest.approx(want, rel=1e-9), trial
    assert compare.wilcoxon_p(np.zeros(5)) is None


def test_bootstrap_vs_plain_loop():
    rng = np.random.default_rng(1)
    a, b = rng.integers(1, 50, 17).astype(float), rng.integers(1, 50, 17).astype(float)
    groups = np.array(["c1"] * 5 + ["c0"] * 9 + ["c2"] * 3)
    n_boot, seed = 300, 7
    got = compare.bootstrap_sums([a, b], groups, n_boot, seed)
    # the same draws, consumed by a plain loop: groups in sorted order, (n_boot, n_g) each
    loop_rng = np.random.default_rng(seed)
    want = [[0.0, 0.0] for _ in range(n_boot)]
    for g in sorted(set(groups)):
        idx = [i for i in range(len(a)) if groups[i] == g]
        draws = loop_rng.integers(0, len(idx), size=(n_boot, len(idx)))
        for r in range(n_boot):
            for j in draws[r]:
                want[r][0] += a[idx[j]]
                want[r][1] += b[idx[j]]
    np.testing.assert_allclose(got, np.array(want))
    # stratified: each resample keeps every group's size, so a constant per group is exact
    const = np.where(groups == "c0", 1.0, 0.0)
    np.testing.assert_array_equal(compare.bootstrap_sums([const], groups, 50, 0)[:, 0], 9.0)


def test_rule_forms_pairs_each_metric_within_cities_and_skips_undefined_queries():
    from experiments.tuning.rule_forms import METRICS, paired

    rng = np.random.default_rng(3)
    n = 40
    city = np.repeat([100, 101], [25, 15])
    base = {"rank": rng.integers(1, 30, n).astype(float), "AP": rng.random(n)}
    form = {"rank": base["rank"] - rng.integers(0, 3, n), "AP": base["AP"] + 0.1}
    form["AP"][[3, 30]] = np.nan  # a query whose AP is undefined is left out of AP's pair
    for m in (base, form):
        m["R@1"], m["R@10"] = (m["rank"] == 1).astype(float), (m["rank"] <= 10).astype(float)
        m["AUROC"] = m["AP"]
        m["N@10"] = np.full(n, np.nan)  # a dataset that marks no nuisance
    got = paired(form, base, city)
    assert np.isnan(got["N@10"]).all()  # no pair: NaN, not a bootstrap of nothing
    assert list(got) == list(METRICS)
    d = form["rank"] - base["rank"]
    sums = compare.bootstrap_sums([d], city)[:, 0] / n  # the reports' stratified bootstrap
    assert got["rank"] == pytest.approx((d.mean(), *np.percentile(sums, [2.5, 97.5])))
    assert got["rank"][2] <= 0  # the form never ranks worse: the CI cannot lie above 0
    mean, lo, hi = got["AP"]
    assert mean == pytest.approx(0.1) and lo == pytest.approx(0.1) and hi == pytest.approx(0.1)


def test_paired_alignment_rows_with_different_queries(tmp_path):
    # baseline has frames 1..4 of city-0 and 1..2 of city-1; "better" lacks frame 4 of city-0,
    # has an extra frame 9, and city-1's frame 1 -- only (city, frame) present in both count.
    _write_run(tmp_path / "b0", {1: 10, 2: 20, 3: 30, 4: 40}, overrides=["row=baseline"])
    _write_run(tmp_path / "b1", {1: 8, 2: 8}, city="city-1", overrides=["row=baseline"])
    _write_run(tmp_path / "a0", {1: 5, 2: 20, 3: 40, 9: 1}, overrides=["row=better"])
    _write_run(tmp_path / "a1", {1: 4}, city="city-1", overrides=["row=better"])
    table = compare.build_report(compare.find_runs([tmp_path]), n_boot=500)
    assert [e["row"] for e in table] == ["baseline", "better"]
    base, better = table
    assert base["n_queries"] == 6 and better["n_queries"] == 5 and base["gain"] is None
    assert better["n_paired"] == 4  # city-0 frames 1, 2, 3 and city-1 frame 1
    # paired means: A = (5 + 20 + 40 + 4) / 4, B = (10 + 20 + 30 + 8) / 4
    assert better["gain"] == pytest.approx(1 - 69 / 68)
    assert (better["win"], better["tie"], better["loss"]) == (0.5, 0.25, 0.25)
    assert better["ci_low"] <= better["gain"] <= better["ci_high"]
    assert better["wilcoxon_p"] == pytest.approx(compare.wilcoxon_p([-5, 0, 10, -4]))


def test_recall_at_1_is_paired_like_the_other_metrics(tmp_path):
    """``--metric recall@1``: the share of paired queries whose first survivor is a change (a
    miss, rank 41 here, never is), its relative gain and the share of queries each row wins."""
    _write_run(tmp_path / "b", {1: 1, 2: 3, 3: 1, 4: 41, 5: 2}, overrides=["row=baseline"])
    _write_run(tmp_path / "a", {1: 1, 2: 1, 3: 2, 4: 41, 5: 1}, overrides=["row=better"])
    table = compare.build_report(compare.find_runs([tmp_path]), metric="recall@1", n_boot=500)
    base, better = table
    assert base["recall@1"] == pytest.approx(2 / 5) and better["recall@1"] == pytest.approx(3 / 5)
    assert better["gain"] == pytest.approx(3 / 2 - 1)
    assert (better["win"], better["tie"], better["loss"]) == (0.4, 0.4, 0.2)
    assert better["ci_low"] <= better["gain"] <= better["ci_high"]


def test_the_nuisance_share_is_paired_over_the_queries_that_mark_any(tmp_path):
    """``--metric top10_nuisance_share``: lower is better; a query whose frame marks no nuisance
    (an empty cell) is not paired, and a queries.csv written before the column pairs nothing."""
    ranks = {1: 1, 2: 3, 3: 1, 4: 2, 5: 2}
    _write_run(tmp_path / "b", ranks, overrides=["row=baseline"], share=[0.2, 0.4, "", 0.0, 0.4])
    _write_run(tmp_path / "a", ranks, overrides=["row=better"], share=[0.1, 0.4, 0.9, 0.1, 0.1])
    base, better = compare.build_report(compare.find_runs([tmp_path]),
                                        metric="top10_nuisance_share", n_boot=500)  # fmt: skip
    assert better["n_paired"] == 4  # query 3 marks none in the reference
    assert better["gain"] == pytest.approx(1 - 0.7 / 1.0)  # the share's relative reduction
    assert (better["win"], better["tie"], better["loss"]) == (0.5, 0.25, 0.25)
    assert better["ci_low"] <= better["gain"] <= better["ci_high"]
    _write_run(tmp_path / "old", ranks, overrides=["row=old"])  # no share column filled
    table = compare.build_report(compare.find_runs([tmp_path]), ref="old",
                                 metric="top10_nuisance_share", n_boot=200)  # fmt: skip
    assert all(r["n_paired"] == 0 and r["gain"] is None for r in table if r["row"] != "old")


def test_multirun_dir_names_rows_and_pools_seeds(tmp_path, capsys):
    sweep = tmp_path / "multirun" / "2025-01-01"
    rng = np.random.default_rng(2)
    for job, (upd, seed) in enumerate([(u, s) for u in ("baseline", "time") for s in (0, 1)]):
        ranks = {f: int(r) for f, r in zip(range(10, 40), rng.integers(1, 41, 30), strict=True)}
        if upd == "time":
            ranks = {f: max(1, r - 5) for f, r in ranks.items()}
        _write_run(sweep / f"{job}", ranks, seed=seed,
                   overrides=[f"upd={upd}", f"seed={seed}", "dataset.city_seed=3"],
                   ap=[0.5] * 30, pixel_f1=0.25)  # fmt: skip
    assert report.main([str(tmp_path / "multirun"), "--ref", "upd=baseline"]) == 0
    out = sweep.parent
    for name in ("report.md", "report.csv", "report.png"):
        assert (out / name).is_file(), name
    with open(out / "report.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["row"] for r in rows] == ["upd=baseline", "upd=time"]
    assert all(r["n_queries"] == "60" and r["n_runs"] == "2" for r in rows)  # seeds pooled
    assert float(rows[1]["n_paired"]) == 60 and float(rows[1]["gain"]) > 0
    assert float(rows[0]["mean_ap"]) == 0.5 and float(rows[0]["pixel_f1"]) == 0.25
    assert "upd=time" in (out / "report.md").read_text() and "upd=time" in capsys.readouterr().out


def test_loose_run_dirs_and_default_ref(tmp_path):
    a = _write_run(tmp_path / "x" / "full", {1: 3, 2: 5})  # no .hydra: named by its folder
    b = _write_run(tmp_path / "y" / "plain_baseline", {1: 6, 2: 5})
    c = _write_run(tmp_path / "z", {1: 2, 2: 2}, overrides=[])  # a Hydra run, no overrides
    runs = compare.find_runs([a, b, c])
    assert sorted(r.row for r in runs) == ["default", "full", "plain_baseline"]
    table = compare.build_report(runs, n_boot=200)
    assert table[0]["row"] == "plain_baseline"  # the row named like "baseline"
    full = next(e for e in table if e["row"] == "full")
    assert full["gain"] == pytest.approx(1 - 8 / 11) and full["n_paired"] == 2
    assert full["mean_ap"] is None  # empty ap column: no NaN in the report
    sweep.write_report(table, tmp_path / "out")
    assert "nan" not in (tmp_path / "out" / "report.csv").read_text().lower()
    assert not math.isnan(table[0]["mean_rank"])


def test_bad_input_is_named(tmp_path):
    with pytest.raises(ReportError, match="no run"):
        compare.find_runs([tmp_path])
    d = _write_run(tmp_path / "r", {1: 3})
    (d / "queries.csv").write_text("frame,rank,miss\n1,three,0\n")
    with pytest.raises(ReportError, match=r"queries.csv: line 2: column 'rank'"):
        compare.find_runs([tmp_path])
    (d / "queries.csv").write_text("frame,miss\n1,0\n")
    with pytest.raises(ReportError, match=r"missing column\(s\) \['rank'\]"):
        compare.find_runs([tmp_path])
    _write_run(tmp_path / "s", {1: 3})
    (d / "queries.csv").unlink()
    runs = compare.find_runs([tmp_path])
    with pytest.raises(ReportError, match="--ref 'nope'"):
        compare.build_report(runs, ref="nope", n_boot=10)
    with pytest.raises(ReportError, match="--metric"):
        compare.build_report(runs, metric="f1", n_boot=10)


def test_row_names_keep_method_overrides_and_groups_keep_the_dataset():
    from placechange_jax.evaluation.compare import config_name, group_key

    base = ["experiment=table_a", "row=tn30_ts100", "dataset.city_seed=3"]
    assert config_name(base, "x") == "tn30_ts100"
    assert config_name(
        [*base, "nuisance.positives=unmatched", "classifier.c_points=1024"], "x"
    ) == ("tn30_ts100 classifier.c_points=1024 nuisance.positives=unmatched")
    assert config_name(["nuisance=off", "seed=2", "hydra.run.dir=/tmp/r"], "x") == "nuisance=off"
    assert config_name(None, "folder") == "folder"
    assert config_name(["row=baseline", "dataset=pcd", "dataset.pairs=0:50"], "x") == "baseline"
    one = {"dataset": {"sequence": "pcd-abc", "city_seed": None}, "settings": {"seed": 0}}
    two = {"dataset": {"sequence": "pcd-def", "city_seed": None}, "settings": {"seed": 0}}
    assert group_key(["dataset.pairs=0:50"], one) != group_key(["dataset.pairs=50:100"], two)
    # an override that does not change the sequence (its size named or not) still pairs
    assert group_key(["dataset.size=default"], one) == group_key([], one)
    # a run that loads the city's own experience (city + 100) pairs with one that loads none;
    # another experience city is another group
    city = {"sequence": "city-s3", "city_seed": 3}
    runs = [{"dataset": {**city, "experience_seed": e}, "settings": {"seed": 0}}
            for e in (103, None, 7)]  # fmt: skip
    assert group_key([], runs[0]) == group_key([], runs[1]) != group_key([], runs[2])
    assert group_key(["dataset.experience_seed=7"], runs[1]) == group_key([], runs[2])


def test_settings_that_do_not_change_results_stay_out_of_row_names(tmp_path):
    # two tiny-city runs made as a new user would, with paths.root=DIR: rows are the methods
    a = _write_run(tmp_path / "a", {1: 3, 2: 5}, overrides=["dataset.size=tiny", "paths.root=/x"])
    b = _write_run(tmp_path / "b", {1: 4, 2: 2}, overrides=[
        "dataset.size=tiny", "nuisance=off", "paths.root=/x", "paths.cache_dir=/y",
        "compute.max_bytes=1000000", "compute=default", "experiment.figures=false",
        "hydra.job.chdir=true", "features.workers=1"])  # fmt: skip
    assert sorted(r.row for r in compare.find_runs([a, b])) == ["default", "nuisance=off"]
    assert compare.config_name(["experiment.tn_sweep=[10]", "compute.shard=true"], "x") == (
        "experiment.tn_sweep=[10]"
    )


def _drawn_outside(fig) -> list[str]:
    """The axis labels and tick labels of a matplotlib figure drawn (partly) outside it."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas = FigureCanvasAgg(fig)  # the report closed it
    canvas.draw()
    renderer = canvas.get_renderer()
    w, h = canvas.get_width_height()
    texts = []
    for ax in fig.axes:
        texts += [ax.xaxis.label, ax.yaxis.label, ax.title]
        for axis in (ax.xaxis, ax.yaxis):  # the ticks drawn: those inside the view
            lo, hi = sorted(axis.get_view_interval())
            texts += [t.label1 for t in axis.get_major_ticks() if lo <= t.get_loc() <= hi]
    out = []
    for t in texts:
        if t.get_text() and t.get_visible():
            box = t.get_window_extent(renderer)
            if box.x0 < -1 or box.y0 < -1 or box.x1 > w + 1 or box.y1 > h + 1:
                out.append(t.get_text())
    return out


def test_report_png_keeps_every_label_inside(tmp_path, monkeypatch):
    import matplotlib.figure

    figs = []
    save = matplotlib.figure.Figure.savefig
    monkeypatch.setattr(matplotlib.figure.Figure, "savefig",
                        lambda self, *a, **k: (figs.append(self), save(self, *a, **k))[1])  # fmt: skip
    long = "nuisance=off classifier.c_points=1024 nuisance.positives=random_experience"
    _write_run(tmp_path / "a", {1: 3, 2: 5, 3: 9}, overrides=["row=baseline"])
    _write_run(tmp_path / "b", {1: 4, 2: 2, 3: 1}, overrides=long.split())
    assert report.main([str(tmp_path)]) == 0
    assert figs and (tmp_path / "report.png").is_file()
    assert _drawn_outside(figs[-1]) == []  # was: "mean rank (95 % bootstrap CI; lower is bette"
    labels = [ax.get_xlabel() for ax in figs[-1].axes]
    assert len(labels) == 2 and "gain" in labels[1]  # the forest plot of gains beside the ranks


def test_html_report_links_each_row_to_its_runs_pages(tmp_path, capsys):
    from test_page import parse_page

    sweep = tmp_path / "sweep"
    for job, (row, seed) in enumerate([(r, s) for r in ("baseline", "tn30") for s in (0, 1)]):
        d = _write_run(sweep / str(job), {1: 3 + job, 2: 5, 3: 7 - job}, seed=seed,
                       overrides=[f"row={row}", f"seed={seed}"])  # fmt: skip
        if job != 3:  # a run without a page links its summary.json
            (d / "report.html").write_text("<html></html>")
    assert report.main([str(sweep), "--html", "--out", str(tmp_path / "out")]) == 0
    assert SWEEP_PAGE in capsys.readouterr().out
    p = parse_page(tmp_path / "out" / SWEEP_PAGE)  # every link resolves
    assert [r["data-order"] for r in p.rows] == ["0", "1"]
    links = [r for r in p.refs if r.endswith(("report.html", "summary.json"))]
    assert len(links) == 4 and sum(r.endswith("summary.json") for r in links) == 1
    assert "report.png" in p.refs and {h["data-key"] for h in p.heads} >= {"mean_rank", "gain"}


def test_table_a_pairs_each_row_with_its_twin_in_another_sweep(tmp_path):
    from experiments import table_a

    # two sweeps of every Table A row on two cities; the twin's rows carry an extra override
    ranks = {r: ({1: 10 + i, 2: 20}, {1: 8, 2: 4 + i}) for i, (r, *_) in enumerate(table_a.ROWS)}
    for name, extra, scale in (("svm", [], 1), ("mem", ["anomaly.scorer=memory"], 2)):
        for row, per_city in ranks.items():
            for c, rk in enumerate(per_city):
                over = [f"row={row}", f"dataset.city_seed={c}", *extra]
                _write_run(tmp_path / name / f"{row}_{c}", {f: v // scale for f, v in rk.items()},
                           city=f"city-{c}", overrides=over)  # fmt: skip
    text = table_a.write_paired(tmp_path / "mem", tmp_path / "svm", tmp_path / "out").read_text()
    for row, (a, b) in ranks.items():
        twin = np.array([*a.values(), *b.values()])
        mine = twin // 2
        line = next(x for x in text.splitlines() if x.startswith(f"| {row} |"))
        gain = 1 - mine.mean() / twin.mean()  # every query halved: the gain a hand sum gives
        assert f"| {twin.mean():.2f} | {mine.mean():.2f} | {gain:+.1%} [" in line, line


def test_the_sweep_page_never_replaces_a_run_page(tmp_path, capsys):
    # `placechange-report A B --html` wrote its page over A's report.html (which then linked to
    # itself); it goes beside the runs, under its own name, with the rest of the report
    runs = tmp_path / "runs"
    pages = {}
    for name, ranks in (("a", {1: 3, 2: 5}), ("b", {1: 4, 2: 2})):
        d = _write_run(runs / name, ranks, overrides=[f"row={name}"])
        pages[name] = f"<html><body>the run page of {name}</body></html>"
        (d / "report.html").write_text(pages[name])
    assert report.main([str(runs / "a"), str(runs / "b"), "--html"]) == 0
    for name, text in pages.items():
        assert (runs / name / "report.html").read_text() == text
    assert sorted(p.name for p in runs.iterdir() if p.is_file()) == sorted(
        ["report.md", "report.csv", "report.png", SWEEP_PAGE]
    )
    assert str(runs / SWEEP_PAGE) in capsys.readouterr().out
    # one run folder: the report goes into it, and its page still stays the run's
    assert report.main([str(runs / "a"), "--html"]) == 0
    assert (runs / "a" / "report.html").read_text() == pages["a"]
    assert (runs / "a" / SWEEP_PAGE).is_file()
    assert sweep.default_out([runs / "a" / "x", runs / "b"]) == runs.resolve()
    with pytest.raises(ReportError, match="give --out"):  # nothing but / holds them
        sweep.default_out([Path("/one_place"), Path("/another")])


def test_one_config_run_into_two_folders_keeps_two_rows(tmp_path, capsys):
    # `placechange-report runs/def1 runs/def2` (the same command twice): the two answered the same
    # queries; pooled, the second run's were silently dropped and the report had one row
    a = _write_run(tmp_path / "runs" / "def1", {1: 3, 2: 5}, overrides=[])
    b = _write_run(tmp_path / "runs" / "def2", {1: 4, 2: 9}, overrides=[])
    runs = compare.find_runs([a, b])
    assert [r.row for r in runs] == ["default [def1]", "default [def2]"]
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and "'default'" in err and "default [def2]" in err
    table = compare.build_report(runs, n_boot=50)
    assert [e["row"] for e in table] == ["default [def1]", "default [def2]"]
    assert table[1]["mean_rank"] == 6.5 and table[1]["n_paired"] == 2
    # seeds of one config (each its own queries) still pool into one row, with no line
    for seed in (0, 1):
        _write_run(tmp_path / "sweep" / str(seed), {1: 3 + seed}, seed=seed,
                   overrides=[f"seed={seed}"])  # fmt: skip
    assert [r.row for r in compare.find_runs([tmp_path / "sweep"])] == ["default", "default"]
    assert capsys.readouterr().err == ""
    # two sweeps of the same seeds: a row per sweep, each pooling its seeds
    for seed in (0, 1):
        _write_run(tmp_path / "again" / str(seed), {1: 5}, seed=seed, overrides=[f"seed={seed}"])
    rows = compare.pool_rows(compare.find_runs([tmp_path / "sweep", tmp_path / "again"]))
    assert {k: v.n_runs for k, v in rows.items()} == {"default [sweep]": 2, "default [again]": 2}


def test_a_run_killed_while_writing_is_skipped_with_a_line(tmp_path, capsys):
    good = _write_run(tmp_path / "good", {1: 3, 2: 5})
    summary = json.loads((good / "summary.json").read_text())
    text = (good / "queries.csv").read_text()
    lines = text.splitlines(keepends=True)

    def run(name: str, queries: str | None, with_summary: bool = True) -> Path:
        d = tmp_path / name
        d.mkdir()
        if with_summary:
            (d / "summary.json").write_text(json.dumps({**summary, "n_queries": 2}))
        if queries is not None:
            (d / "queries.csv").write_text(queries)
        return d

    killed = [
        run("no_queries", None),  # killed between summary.json and queries.csv
        run("cut_mid_line", text[: len(text) - 7]),  # a partial (non-atomic) write
        run("one_row_short", "".join(lines[:2])),  # cut at a line's end: fewer rows than queries
        run("no_summary", text, with_summary=False),  # killed between queries.csv and summary
    ]
    runs = compare.find_runs([tmp_path])
    assert [r.path for r in runs] == [good.resolve()]
    err = capsys.readouterr().err.splitlines()
    assert len(err) == len(killed)
    for d in killed:
        assert sum(str(d.resolve()) in line for line in err) == 1, d.name
    assert any("1 queries, summary.json 2" in line for line in err)
    assert any("ends mid-line" in line for line in err)


@pytest.mark.slow
def test_the_sweep_page_fits_a_1280_pixel_window(tmp_path):
    """In headless Chromium at 1,280 px: the page never scrolls sideways (it did: 16 columns of
    numbers and long row names); a table wider than the window scrolls inside its own box."""
    from test_page import _browser, _chromium

    assert _chromium(), "chromium is not installed: apt-get install -y chromium (.ci/run does)"
    names = ["row=baseline", "nuisance=off classifier.c_points=1024 nuisance.positives="
             "random_experience", "anomaly=memory anomaly.scope=neighbours"]  # fmt: skip
    rng = np.random.default_rng(0)
    for j, name in enumerate(names):
        for seed in (0, 1):
            ranks = {f: int(r) for f, r in zip(range(30), rng.integers(1, 41, 30), strict=True)}
            _write_run(tmp_path / "sweep" / f"{j}_{seed}", ranks, seed=seed,
                       overrides=[*name.split(), f"seed={seed}"], ap=[0.5] * 30)  # fmt: skip
    assert report.main([str(tmp_path / "sweep"), "--html"]) == 0
    page = tmp_path / "sweep" / SWEEP_PAGE
    probe = tmp_path / "sweep" / "probe.html"  # the page, and a script that reports its width
    probe.write_text(page.read_text().replace("</body>", "<script>document.body.setAttribute("
                     "'data-width', document.documentElement.scrollWidth)</script></body>"))  # fmt: skip
    done = _browser(probe.resolve().as_uri(), tmp_path, "--dump-dom", "--window-size=1280,900")
    assert done.returncode == 0, done.stderr[-2000:]
    width = int(re.search(r'data-width="(\d+)"', done.stdout).group(1))
    assert width <= 1280, width


def test_a_query_with_nothing_to_find_is_counted_apart_from_the_misses(tmp_path):
    """queries.csv leaves ``ap`` empty where no feature lies inside a change: such a miss ranks
    by the miss rule but the report counts it apart, as the run's summary does."""
    run = _write_run(tmp_path / "a", {1: 3, 2: 41, 3: 41}, ap=[0.5, 0.1, ""])
    (row,) = compare.pool_rows(compare.find_runs([run])).values()
    m = compare.row_metrics(row, n_boot=10)
    assert (m["misses"], m["n_no_positive"], m["mean_rank"]) == (1, 1, 85 / 3)


def _kinds(**per_kind) -> dict:
    """summary.json's ``per_kind``: kind -> (n_boxes, recall@10)."""
    return {k: {"n_boxes": n, "recall@10": r} for k, (n, r) in per_kind.items()}


def test_per_kind_recall_nuisance_share_and_chance_ap_pool_by_their_weights(tmp_path, capsys):
    """Two seeds of one row: each run's recall@10 of a kind weighted by its boxes of it, its
    nuisance share by the queries that mark nuisances, its chance AP by its queries with an AP."""
    _write_run(tmp_path / "a0", {1: 1, 2: 3, 3: 41, 4: 7}, seed=0, overrides=["row=a", "seed=0"],
               ap=[0.5, 0.4, "", 0.3],  # 3 queries with an AP
               summary={"per_kind": _kinds(added=(6, 0.5), moved=(2, 1.0)), "chance_ap": 0.1,
                        "top10_nuisance_share": 0.2, "n_nuisance_queries": 3})  # fmt: skip
    _write_run(tmp_path / "a1", {1: 2, 2: 5}, seed=1, overrides=["row=a", "seed=1"],
               ap=[0.6, 0.2],  # 2 queries with an AP
               summary={"per_kind": _kinds(added=(2, 0.0), removed=(4, 0.25)), "chance_ap": 0.2,
                        "top10_nuisance_share": 0.5, "n_nuisance_queries": 1})  # fmt: skip
    # the reference: one run, only added boxes, no frame marks a nuisance
    _write_run(tmp_path / "b0", {1: 4, 2: 6}, seed=0, overrides=["row=baseline", "seed=0"],
               ap=[0.3, 0.1],
               summary={"per_kind": _kinds(added=(8, 0.25)), "chance_ap": 0.05,
                        "top10_nuisance_share": None, "n_nuisance_queries": 0})  # fmt: skip
    base, a = compare.build_report(compare.find_runs([tmp_path]), n_boot=50)
    assert (base["row"], a["row"]) == ("baseline", "a")
    assert a["recall@10.added"] == pytest.approx((6 * 0.5 + 2 * 0.0) / 8)  # 0.375, not 0.25
    assert a["n_boxes.added"] == 8
    assert (a["recall@10.moved"], a["n_boxes.moved"]) == (1.0, 2)
    assert (a["recall@10.removed"], a["n_boxes.removed"]) == (0.25, 4)
    assert a["top10_nuisance_share"] == pytest.approx((3 * 0.2 + 1 * 0.5) / 4)  # 0.275
    assert a["n_nuisance_queries"] == 4
    assert a["chance_ap"] == pytest.approx((3 * 0.1 + 2 * 0.2) / 5)  # 0.14
    assert a["mean_ap"] == pytest.approx((0.5 + 0.4 + 0.3 + 0.6 + 0.2) / 5)  # over the same 5
    # a kind that only the other row has: None with no box, never NaN
    assert (base["recall@10.moved"], base["n_boxes.moved"]) == (None, 0)
    assert (base["recall@10.added"], base["chance_ap"]) == (0.25, 0.05)
    assert (base["top10_nuisance_share"], base["n_nuisance_queries"]) == (None, 0)
    assert sweep.report_kinds([base, a]) == ["added", "moved", "removed"]

    assert report.main([str(tmp_path), "--html"]) == 0
    printed = capsys.readouterr().out
    with open(tmp_path / "report.csv") as f:
        reader = csv.DictReader(f)
        rows, header = list(reader), reader.fieldnames
    # the new keys come after the columns the report always had
    assert header.index("chance_ap") > header.index("wilcoxon_p")
    assert float(rows[1]["recall@10.added"]) == pytest.approx(0.375)
    assert float(rows[1]["top10_nuisance_share"]) == pytest.approx(0.275)
    assert float(rows[1]["chance_ap"]) == pytest.approx(0.14)
    assert rows[0]["recall@10.moved"] == "" and rows[0]["top10_nuisance_share"] == ""
    md = (tmp_path / "report.md").read_text()
    page = (tmp_path / SWEEP_PAGE).read_text()
    for text in (md, printed, page):
        for want in ("chance AP", "0.140", "added R@10", "moved R@10", "removed R@10",
                     "top-10 on nuisances", "0.375 (8)", "27.5% (4)", "0.250 (4)"):  # fmt: skip
            assert want in text, (want, text[:2000])
    # the markdown's AP and chance AP stand side by side; the kinds table has one line a row
    head = next(x for x in md.splitlines() if x.startswith("| row | n |"))
    assert "| AP | chance AP |" in head
    kinds_head = "| row | added R@10 | moved R@10 | removed R@10 | top-10 on nuisances |"
    assert kinds_head in md.splitlines()
    assert "| a | 0.375 (8) | 1.000 (2) | 0.250 (4) | 27.5% (4) |" in md.splitlines()
    assert "| baseline | 0.250 (8) | — | — | — |" in md.splitlines()


def test_an_older_summary_still_reports_with_empty_columns(tmp_path, capsys):
    """A run written before summary.json had ``per_kind``, ``top10_nuisance_share`` and
    ``chance_ap`` reports as before, its new columns empty ("—" / ""), never NaN; beside it a
    newer run's kinds."""
    _write_run(tmp_path / "old", {1: 3, 2: 5}, overrides=["row=baseline"], ap=[0.5, 0.25])
    _write_run(tmp_path / "new", {1: 2, 2: 5}, overrides=["row=new"], ap=[0.5, 0.5],
               summary={"per_kind": _kinds(added=(3, 1 / 3)), "chance_ap": 0.1,
                        "top10_nuisance_share": 0.1, "n_nuisance_queries": 2})  # fmt: skip
    old, new = compare.build_report(compare.find_runs([tmp_path]), n_boot=50)
    assert old["row"] == "baseline" and old["mean_ap"] == 0.375 and old["gain"] is None
    for k in ("chance_ap", "top10_nuisance_share", "n_nuisance_queries", "recall@10.added"):
        assert old[k] is None, k
    assert old["n_boxes.added"] == 0 and new["recall@10.added"] == pytest.approx(1 / 3)
    # only old runs: no kind at all, and the rest of the report as it always was
    table = compare.build_report(compare.find_runs([tmp_path / "old"]), n_boot=50)
    assert sweep.report_kinds(table) == [] and table[0]["chance_ap"] is None
    assert sweep.kind_table(table) == (["row", "top-10 on nuisances"], [["baseline", "—"]])

    assert report.main([str(tmp_path)]) == 0
    printed = capsys.readouterr().out
    csv_text = (tmp_path / "report.csv").read_text()
    md = (tmp_path / "report.md").read_text()
    for text in (csv_text, md, printed):
        assert "nan" not in text.lower() and "none" not in text.lower()
    rows = list(csv.DictReader(csv_text.splitlines()))
    assert rows[0]["chance_ap"] == "" and rows[0]["recall@10.added"] == ""
    assert rows[0]["n_nuisance_queries"] == "" and float(rows[0]["mean_ap"]) == 0.375
    line = next(x for x in md.splitlines() if x.startswith("| baseline | 2 |"))
    assert "| 0.375 | — |" in line  # AP, then its chance level: not recorded
    assert "| baseline | — | — |" in md.splitlines()  # added R@10, top-10 on nuisances
    assert "| new | 0.333 (3) | 10.0% (2) |" in md.splitlines()
