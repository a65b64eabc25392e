"""report.html of a tiny-city run: it parses, one row per query worst first, every file it names
exists, it only reads the run; in headless Chromium (slow) it sorts and draws without errors."""

from __future__ import annotations

import csv
import shutil
import struct
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import cv2
import numpy as np
import pytest

from placechange_jax import pipeline
from placechange_jax.config import Config, replace
from placechange_jax.outputs import page as page_mod


class PageParser(HTMLParser):
    """The parts of a page the tests check: every src / href, the sortable table's rows."""

    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.refs: list[str] = []
        self.rows: list[dict[str, str]] = []  # the attributes of each body row, in page order
        self.heads: list[dict[str, str]] = []
        self.table_attrs: dict[str, str] = {}
        self.scripts = 0
        self._in_table = self._in_body = False
        self._stack: list[str] = []

    def handle_starttag(self, tag, attrs):
        a = {k: v or "" for k, v in attrs}
        if tag not in ("img", "br", "meta", "link", "input"):
            self._stack.append(tag)
        self.refs += [a[k] for k in ("src", "href") if k in a]
        if tag == "table" and "sortable" in a.get("class", ""):
            self.table_attrs, self._in_table = a, True
        elif tag == "tbody" and self._in_table:
            self._in_body = True
        elif tag == "tr" and self._in_body:
            self.rows.append(a)
        elif tag == "th" and "data-key" in a:
            self.heads.append(a)
        elif tag == "script":
            self.scripts += 1

    def handle_endtag(self, tag):
        if tag == "tbody":
            self._in_body = False
        if tag == "table":
            self._in_table = False
        if self._stack and self._stack[-1] == tag:
            self._stack.pop()
        elif tag in self._stack:
            raise AssertionError(f"</{tag}> closes over unclosed {self._stack[-1]!r}")


def parse_page(path: Path) -> PageParser:
    """Parses ``path`` (balanced tags asserted) and checks every local src / href exists."""
    p = PageParser()
    p.feed(path.read_text(encoding="utf-8"))
    p.close()
    for ref in p.refs:
        assert "://" not in ref and not ref.startswith("//"), f"{path.name}: remote {ref}"
        assert (path.parent / ref).exists(), f"{path.name} names a missing file: {ref}"
    return p


def _cfg(root: Path, out: Path, **changes) -> Config:
    base = {"dataset.size": "tiny", "paths.root": str(root), "paths.data_dir": str(root / "data"),
            "paths.cache_dir": str(root / "features"), "features.workers": 1,
            "features.progress": False, "upd.places_per_frame": 0.1,
            "experiment.tn_sweep": (10.0, 50.0), "experiment.weight_sweep": (0.0, 1.0),
            "output_dir": str(out)}  # fmt: skip
    return replace(Config(), **{**base, **changes})


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A tiny-city run with figures; the stage the page read, and copies taken before it."""
    home = tmp_path_factory.mktemp("page")
    seen = {}
    real = pipeline.write_page

    def spy(out, summary, inputs, places, stage):
        before = {k: np.array(stage.result[k], copy=True) for k in ("keep", "rank", "ap", "auroc")}
        before["anomaly"] = np.array(stage.anomaly, copy=True)
        seen.update(stage=stage, before=before, seconds=dict(summary["seconds"]), inputs=inputs,
                    places=places)  # fmt: skip
        return real(out, summary, inputs, places, stage)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(pipeline, "write_page", spy)
        summary = pipeline.run(_cfg(home, home / "run"))
    return {"dir": home / "run", "summary": summary, **seen}


def test_page_parses_and_every_file_it_names_exists(run):
    path = run["dir"] / "report.html"
    assert run["summary"]["page"] == "report.html" and "page" in run["summary"]["seconds"]
    p = parse_page(path)
    assert p.scripts == 1 and {h["data-key"] for h in p.heads} >= {"rank", "ap", "auroc", "place"}
    text = path.read_text()
    for name in run["summary"]["figures"]:  # Figs A / C / D and the Tn sweep are embedded
        assert f'src="{name}"' in text
    for name in ("tn_sweep.png", "weight_sweep.png"):  # Tn's (ignored by soft) and the weight's
        assert f'src="page/{name}"' in text and (run["dir"] / "page" / name).is_file()
    for word in ("mean rank", "recall@10", "AUROC", "nuisance", "provenance", "peak RSS"):
        assert word.lower() in text.lower(), word
    commit = run["summary"]["provenance"]["git"]["commit"]
    assert commit is None or commit in text
    l2 = run["summary"]["provenance"]["cpu"]["l2"]  # the host's L2: which of a kind's hosts ran
    assert l2 is None or f"L2 {l2}" in text
    jpgs = [r for r in p.refs if r.endswith(".jpg")]
    assert jpgs and all(r.startswith("page/") for r in jpgs)
    assert all(cv2.imread(str(run["dir"] / r)) is not None for r in set(jpgs))


def test_one_row_per_query_worst_rank_first(run):
    p = parse_page(run["dir"] / "report.html")
    with open(run["dir"] / "queries.csv") as f:
        queries = list(csv.DictReader(f))
    assert sorted(int(r["data-frame"]) for r in p.rows) == sorted(int(q["frame"]) for q in queries)
    by_frame = {int(q["frame"]): q for q in queries}
    # worst first: misses, then rank descending, ties in query order
    index = {int(q["frame"]): i for i, q in enumerate(queries)}
    want = sorted(by_frame, key=lambda f: (-int(by_frame[f]["miss"]), -int(by_frame[f]["rank"]),
                                           index[f]))  # fmt: skip
    assert [int(r["data-frame"]) for r in p.rows] == want
    for r in p.rows:
        q = by_frame[int(r["data-frame"])]
        assert float(r["data-rank"]) % 1e9 == int(q["rank"])
        assert int(r["data-survivors"]) == int(q["n_survivors"])
        assert int(r["data-place"]) == int(q["place"])
        ap = float(r["data-ap"])
        assert (np.isnan(ap) and q["ap"] == "") or ap == pytest.approx(float(q["ap"]), rel=1e-5)


def test_the_page_only_reads_the_run(run):
    st, before = run["stage"], run["before"]
    for k in ("keep", "rank", "ap", "auroc"):
        np.testing.assert_array_equal(np.asarray(st.result[k]), before[k])
    np.testing.assert_array_equal(np.asarray(st.anomaly), before["anomaly"])
    assert "page" not in run["seconds"]  # the page saw the stages before it


def test_query_order_and_thumbnail():
    result = {"rank": np.array([3, 9, 1, 9]), "miss": np.array([0, 0, 1, 0])}
    assert page_mod.query_order(result).tolist() == [2, 1, 3, 0]
    rng = np.random.default_rng(0)
    img = np.full((240, 320, 3), 90, np.uint8)
    xy = rng.uniform(0, [320, 240], (50, 2))
    mask, keep = np.arange(50) < 45, np.arange(50) % 3 > 0
    anomaly = rng.normal(size=50)
    inside = np.zeros(50, bool)
    inside[7] = True
    box = np.array([[10.0, 10.0, 100.0, 80.0]])
    out = page_mod.draw_query(img, xy, mask, keep & mask, anomaly, inside, box, None, top_k=10)
    assert out.shape == img.shape and (out != img).any(axis=2).sum() > 500
    assert (out == page_mod.GT).all(axis=2).sum() > 300  # the box's outline
    gt = np.zeros((240, 320), bool)
    gt[100:150, 100:200] = True
    big = np.kron(img, np.ones((2, 2, 1), np.uint8))  # 640 wide: drawn at THUMB_WIDTH
    out = page_mod.draw_query(big, xy * 2, mask, keep, anomaly, None, box, np.kron(gt, np.ones(
        (2, 2), bool)), top_k=10)  # fmt: skip
    assert out.shape[1] == page_mod.THUMB_WIDTH
    assert (out == page_mod.GT).all(axis=2).sum() > 100  # the mask's outline


class Cells(HTMLParser):
    """The text of each cell of the table with class ``kinds`` (a cell's pieces joined by " ")."""

    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.rows: list[list[str]] = []
        self._in = False
        self._cell: list[str] | None = None

    def handle_starttag(self, tag, attrs):
        if tag == "table":
            self._in = "kinds" in (dict(attrs).get("class") or "")
        elif self._in and tag == "tr":
            self.rows.append([])
        elif self._in and tag in ("td", "th"):
            self._cell = []

    def handle_endtag(self, tag):
        if tag == "table":
            self._in = False
        elif self._in and tag in ("td", "th") and self._cell is not None:
            self.rows[-1].append(" ".join(self._cell))
            self._cell = None

    def handle_data(self, data):
        if self._cell is not None and data.strip():
            self._cell.append(data.strip())


def _rewrite(run, out: Path, summary) -> str:
    """The run's page written again into ``out`` over ``summary`` (the same queries)."""
    from placechange_jax import pipeline as p

    p.write_page(out, summary, run["inputs"], run["places"], run["stage"])
    parse_page(out / "report.html")  # balanced, every file it names exists
    return (out / "report.html").read_text(encoding="utf-8")


def _summary_part(text: str) -> str:
    """The page's summary (metrics, by kind), before the settings."""
    return text.split("<details>")[0]


NEW_KEYS = ("per_kind", "top10_nuisance_share", "n_nuisance_queries", "chance_ap")


def test_the_page_gives_recall_by_kind_the_nuisance_share_and_chance_ap(run, tmp_path):
    # issue 30 §0: per kind the recall@10 of its boxes, the share of the top 10 on known
    # nuisances and the chance AP beside the mean AP; summary.json had them, the page did not
    per_kind = {"added": {"n_boxes": 7, "recall@10": 4 / 7},
                "moved_from": {"n_boxes": 1200, "recall@10": 0.0},
                "<b>odd</b>": {"n_boxes": 2, "recall@10": 0.5}}  # fmt: skip
    summary = {**run["summary"], "per_kind": per_kind, "top10_nuisance_share": 0.41666,
               "n_nuisance_queries": 12, "mean_ap": 0.11349, "chance_ap": 0.0351}  # fmt: skip
    text = _rewrite(run, tmp_path, summary)
    cells = Cells()
    cells.feed(text)
    assert cells.rows == [
        ["kind of change", "boxes", "recall@10"],
        [f"added {page_mod.KINDS['added']}", "7", "0.571"],
        [f"moved_from {page_mod.KINDS['moved_from']}", "1,200", "0.000"],
        ["<b>odd</b>", "2", "0.500"],  # a kind the page has no words for: its name, escaped
    ]
    assert "&lt;b&gt;odd&lt;/b&gt;" in text and "<b>odd</b>" not in text
    assert "<td>mean AP</td><td>0.113 (chance 0.035)</td>" in text
    assert "<b>0.417</b>, over the 12 queries that mark nuisances" in text
    # no query marks a nuisance: said in words, never None / NaN
    summary.update(top10_nuisance_share=None, n_nuisance_queries=0, chance_ap=None)
    part = _summary_part(_rewrite(run, tmp_path, summary))
    assert "— no known nuisances" in part and "chance" not in part
    assert "None" not in part and "NaN" not in part


def test_a_summary_from_before_the_kinds_renders_without_them(run, tmp_path):
    old = {k: v for k, v in run["summary"].items() if k not in NEW_KEYS}
    text = _rewrite(run, tmp_path, old)
    part = _summary_part(text)
    assert "<h2>Metrics</h2>" in part and "mean AP" in part
    assert "Where the top" not in part and "class='kinds'" not in part and "chance" not in part
    assert "nuisances" not in part and "None" not in part and "NaN" not in part
    # per_kind present but empty (a dataset whose queries have no boxes): no table
    text = _rewrite(run, tmp_path, {**old, "per_kind": {}})
    assert "Where the top" not in _summary_part(text)


def test_the_runs_own_page_shows_its_kinds(run):
    # the tiny city states the kinds of its boxes and marks its trees and hedges
    s = run["summary"]
    cells = Cells()
    cells.feed((run["dir"] / "report.html").read_text(encoding="utf-8"))
    assert s["per_kind"] and [r[0].split()[0] for r in cells.rows[1:]] == list(s["per_kind"])
    for row, m in zip(cells.rows[1:], s["per_kind"].values(), strict=True):
        assert row[-2:] == [f"{m['n_boxes']:,}", f"{m['recall@10']:.3f}"]


# ----------------------------------------------------------------------------- in a browser


def _chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


def _browser(url: str, tmp: Path, *extra: str) -> subprocess.CompletedProcess:
    cmd = [_chromium(), "--headless", "--no-sandbox", "--disable-gpu",
           "--disable-background-networking", "--disable-component-update", "--disable-sync",
           "--no-first-run", f"--user-data-dir={tmp / 'profile'}", "--enable-logging=stderr",
           "--v=0", *extra, url]  # fmt: skip
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120)


def _console_errors(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines()
            if "Uncaught" in line or ("CONSOLE" in line and "rror" in line)]  # fmt: skip


@pytest.mark.slow
def test_the_page_in_headless_chromium(run, tmp_path):
    assert _chromium(), "chromium is not installed: apt-get install -y chromium (.ci/run does)"
    url = (run["dir"] / "report.html").resolve().as_uri()
    done = _browser(url + "?sort=ap", tmp_path, "--dump-dom")
    assert done.returncode == 0, done.stderr[-2000:]
    assert not _console_errors(done.stderr), _console_errors(done.stderr)
    dom = PageParser()
    dom.feed(done.stdout)
    assert dom.table_attrs.get("data-sorted") == "ap asc"  # the script ran on ?sort=ap
    ap = [float(r["data-ap"]) for r in dom.rows]
    finite = [a for a in ap if not np.isnan(a)]
    assert finite == sorted(finite) and all(np.isnan(a) for a in ap[len(finite) :])
    assert len(dom.rows) == run["summary"]["n_queries"]
    done = _browser(url + "?sort=place&order=desc", tmp_path, "--dump-dom")
    dom = PageParser()
    dom.feed(done.stdout)
    places = [int(r["data-place"]) for r in dom.rows]
    assert places == sorted(places, reverse=True) and dom.table_attrs["data-sorted"] == "place desc"

    shot = tmp_path / "page.png"
    done = _browser(url, tmp_path, f"--screenshot={shot}", "--window-size=1280,900")
    assert done.returncode == 0 and shot.is_file(), done.stderr[-2000:]
    assert not _console_errors(done.stderr), _console_errors(done.stderr)
    with open(shot, "rb") as f:
        head = f.read(24)
    assert head[:8] == b"\x89PNG\r\n\x1a\n" and struct.unpack(">II", head[16:24]) == (1280, 900)
    img = cv2.imread(str(shot))
    assert img.std() > 20 and len(np.unique(img.reshape(-1, 3), axis=0)) > 200  # not blank


# ----------------------------------------------------------------------------- what it draws


def test_overlays_follow_the_thumbnail_on_a_narrow_frame():
    # The tiny city's 160 x 120 frames became 320 x 120 thumbnails with every overlay drawn at
    # its unscaled position: a van at the right edge was boxed mid-road. Now the thumbnail keeps
    # the aspect ratio (320 x 240) and every overlay moves with it (x 2).
    img = np.full((120, 160, 3), 90, np.uint8)
    xy = np.array([[150.0, 60.0], [20.0, 100.0], [80.0, 30.0]])  # a change at the right edge
    mask, keep = np.ones(3, bool), np.array([True, True, False])
    anomaly, inside = np.array([2.0, 1.0, 0.0]), np.array([True, False, False])
    box = np.array([[130.0, 40.0, 158.0, 80.0]])
    out = page_mod.draw_query(img, xy, mask, keep, anomaly, inside, box, None, top_k=10)
    assert out.shape == (240, 320, 3)
    ys, xs = np.nonzero((out == page_mod.HIT).all(axis=2))  # the hit ring around feature 0
    assert abs(xs.mean() - 300) < 1 and abs(ys.mean() - 120) < 1
    assert xs.max() - xs.min() >= 14  # radius 7 (+ the line): a ring, not a dot
    ys, xs = np.nonzero((out == page_mod.GT).all(axis=2))  # the box, 2 px wide, at twice its place
    assert (xs.min(), xs.max(), ys.min(), ys.max()) == (259, 317, 79, 161)
    # a change mask's outline is scaled the same way (the nearest pixel, no blur)
    gt = np.zeros((120, 160), bool)
    gt[40:80, 130:158] = True
    out = page_mod.draw_query(img, xy, mask, keep, anomaly, None, box, gt, top_k=10)
    ys, xs = np.nonzero((out == page_mod.GT).all(axis=2))
    assert 258 <= xs.min() <= 261 and 313 <= xs.max() <= 317 and 78 <= ys.min() <= 81
    # a 640-wide frame is shrunk to 320, its overlays halved
    big = cv2.resize(img, (640, 480))
    out = page_mod.draw_query(big, xy * 4, mask, keep, anomaly, inside, box * 4, None, top_k=10)
    ys, xs = np.nonzero((out == page_mod.HIT).all(axis=2))
    assert out.shape == (240, 320, 3) and abs(xs.mean() - 300) < 1 and abs(ys.mean() - 120) < 1


def test_fig_d_draws_the_truth_green_as_the_page_says_and_its_title_fits():
    from placechange_jax.outputs import figures

    img = np.full((120, 160, 3), 90, np.uint8)  # the tiny city's frames
    xy = np.array([[20.0, 100.0], [60.0, 90.0]])
    box = np.array([[100.0, 60.0, 150.0, 110.0]])
    out = figures.fig_d(img, xy, np.ones(2, bool), np.array([1.0, 0.5]), box)
    truth = (out == page_mod.GT).all(axis=2)
    assert page_mod.GT == figures.TRUTH and truth[60:111, 99:152].sum() > 150
    assert not (out == figures.YELLOW).all(axis=2).any()
    assert "(green)" in page_mod.FIGURES["fig_d_changes.png"]
    # the title: it was cut at the right edge of a 160-pixel frame; now it shrinks and wraps
    text = "top-2 change features, 1 true change box(es)"
    drawn = np.flatnonzero((figures._label(img, text) != img).any(axis=(0, 2)))
    assert drawn.max() <= img.shape[1] - 3
    lines = figures._wrap(text, cv2.FONT_HERSHEY_SIMPLEX, figures.MIN_SCALE, 148)
    assert " ".join(lines) == text and len(lines) > 1
    for line in lines:
        assert cv2.getTextSize(line, cv2.FONT_HERSHEY_SIMPLEX, figures.MIN_SCALE, 1)[0][0] <= 148
    wide = np.full((480, 640, 3), 90, np.uint8)  # a title that fits stays one line
    rows = np.flatnonzero((figures._label(wide, text) != wide).any(axis=(1, 2)))
    assert rows.max() <= 30


def test_fig_c_shows_what_the_runs_rule_does():
    from placechange_jax.outputs import figures
    from placechange_jax.ranking import Rule

    h, w = 120, 160
    img = np.full((h, w, 3), 90, np.uint8)
    xy = np.array([[20.0 + 20 * i, 80.0] for i in range(6)])  # below the titles
    mask = np.ones(6, bool)
    nuisance = np.array([1.0, 1.0, 1.0, -1.0, -1.0, -1.0])

    def near(out, j, colour, x0=0) -> bool:  # feature j's circle drawn in (about) ``colour``
        x, y = int(xy[j, 0]) + x0, int(xy[j, 1])
        ring = out[y - 4 : y + 5, x - 4 : x + 5].reshape(-1, 3).astype(int)
        return bool((np.abs(ring - np.array(colour)).max(axis=1) <= 30).any())

    # soft: nothing dropped; the top-3 by change alone beside the top-3 under the rule (of 15
    # features: at most a fifth of them)
    soft = Rule("soft", 30.0, 0.7, 0.5)
    xy = np.array([[10.0 + 10 * i, 80.0] for i in range(15)])
    change = 15.0 - np.arange(15)  # top-3: 0, 1, 2
    ranked = change.copy()
    ranked[[1, 3]] = ranked[[3, 1]]  # top-3: 0, 3, 2 (1 moved down, 3 up)
    out = figures.fig_c(img, xy, np.ones(15, bool), np.zeros(15), rule=soft, change=change,
                        ranked=ranked, top=3)  # fmt: skip
    assert out.shape == (h, 2 * w, 3)  # one row: no Tn, no drops
    assert near(out, 1, figures.RED) and not near(out, 1, figures.RED, w)  # moved down
    assert near(out, 3, figures.YELLOW, w) and not near(out, 3, figures.RED)  # moved up
    assert all(near(out, j, figures.GREEN) and near(out, j, figures.GREEN, w) for j in (0, 2))
    assert not any(near(out, j, c, x0) for j in range(4, 15)
                   for c in (figures.RED, figures.GREEN, figures.YELLOW) for x0 in (0, w))  # fmt: skip
    xy = np.array([[20.0 + 20 * i, 80.0] for i in range(6)])
    # decision: the rule's own survivors (score > 0, at most half of them here)
    decision = Rule("decision", 30.0, 0.5, 0.5)
    out = figures.fig_c(img, xy, mask, nuisance, rule=decision)
    assert out.shape == (h, 2 * w, 3)
    for j in range(6):  # kept (left, green) exactly where the nuisance score is not > 0
        assert near(out, j, figures.GREEN) == (nuisance[j] <= 0), j
        assert near(out, j, figures.RED, w) == (nuisance[j] > 0), j
    # the paper's percent rule: one row per Tn
    assert figures.fig_c(img, xy, mask, nuisance).shape == (3 * h, 2 * w, 3)
    # the page's caption names what each rule shows (the panels' titles say which one ran)
    caption = page_mod.FIGURES["fig_c_nuisance.png"]
    assert "Tn = 10 / 30 / 50" in caption and "the soft rule drops none" in caption


def test_query_index_names_the_rule_and_lists_changes_best_first(tmp_path):
    # its header said "Tn=30.0 drop=soft" (Tn plays no part under soft) and its "top 5 changes"
    # showed the change scores, out of the order the soft rule ranked them in
    rng = np.random.default_rng(0)
    q, f = 2, 12
    score = rng.normal(size=(q, f))
    rank = np.argsort(np.argsort(-score, axis=1), axis=1) + 1  # 1 = the highest score
    scores = {"rank": rank, "score": score, "anomaly": rng.normal(size=(q, f)),
              "nuisance": rng.normal(size=(q, f)), "xy": rng.uniform(0, 99, (q, f, 2))}  # fmt: skip
    images = [{"image": f"/x/{i}.png", "place": i, "how": "pose", "distance": 1.0,
               "n_features": f, "n_kept": f, "png": None} for i in range(q)]  # fmt: skip
    result = {"bank": "/b", "version": 1, "tn": 30.0, "drop": "soft", "max_drop": 0.7,
              "weight": 0.25, "images": images}  # fmt: skip
    path = page_mod.write_query_index(tmp_path / "index.html", result, scores)
    text = path.read_text()
    assert "change - 0.25 x nuisance" in text and "Tn=" not in text
    for i in range(q):
        cell = text.split('<td class="nowrap">')[i + 1].split("</td>")[0]
        shown = [float(line.rsplit(" ", 1)[1]) for line in cell.split("<br>")]
        assert len(shown) == 5 and shown == sorted(shown, reverse=True)
        np.testing.assert_allclose(shown, np.sort(score[i])[::-1][:5], rtol=1e-2)
    scores["nuisance"][:] = np.nan  # a bank without a nuisance predictor
    result.update(drop="percent")
    text = page_mod.write_query_index(tmp_path / "index.html", result, scores).read_text()
    assert "nuisance off" in text


def test_a_query_with_nothing_to_find_is_not_shown_as_a_miss(run):
    # the summary counts a query with no feature inside a change apart from the misses; its row
    # said "miss" all the same
    text = (run["dir"] / "report.html").read_text()
    s = run["summary"]
    rows = text.split('<table class="sortable" id="rows">')[1]
    assert rows.count('<span class="miss">miss</span>') == s["misses"]
    assert rows.count("no feature in a change</span>") == s.get("n_no_positive", 0)
    assert s["n_queries"] > s["misses"]


def test_the_page_sweeps_what_the_rule_reads(tmp_path, monkeypatch):
    # under the soft rule the Tn sweep is flat (Tn plays no part); the weight sweep is the one
    # that moves, with the run's own weight on its curve
    import matplotlib.figure

    figs = []
    save = matplotlib.figure.Figure.savefig
    monkeypatch.setattr(matplotlib.figure.Figure, "savefig",
                        lambda self, *a, **k: (figs.append(self), save(self, *a, **k))[1])  # fmt: skip
    rule = {"enabled": True, "drop": "soft", "tn": 30.0, "max_drop": 0.7, "weight": 0.5}
    summary = {"settings": {"nuisance": rule}, "mean_rank": 19.0,
               "tn_sweep": {"10": {"mean_rank": 19.0}, "50": {"mean_rank": 19.0}},
               "weight_sweep": {"0": {"mean_rank": 24.0}, "1": {"mean_rank": 21.0}}}  # fmt: skip
    assert page_mod.sweep_figure(summary, "max_drop", tmp_path / "m.png") is None  # none run
    assert page_mod.sweep_figure(summary, "weight", tmp_path / "w.png").is_file()
    ax = figs[-1].axes[0]
    assert list(ax.lines[0].get_xdata()) == [0.0, 0.5, 1.0] and ax.get_title() == ""
    assert list(ax.lines[0].get_ydata()) == [24.0, 19.0, 21.0]
    assert page_mod.sweep_figure(summary, "tn", tmp_path / "t.png").is_file()
    ax = figs[-1].axes[0]
    assert list(ax.lines[0].get_xdata()) == [10.0, 50.0] and "plays no part" in ax.get_title()
