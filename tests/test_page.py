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
            "experiment.tn_sweep": (10.0, 50.0), "output_dir": str(out)}  # fmt: skip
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
        seen.update(stage=stage, before=before, seconds=dict(summary["seconds"]))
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
    assert 'src="page/tn_sweep.png"' in text and (run["dir"] / "page" / "tn_sweep.png").is_file()
    for word in ("mean rank", "recall@10", "AUROC", "nuisance", "provenance", "peak RSS"):
        assert word.lower() in text.lower(), word
    commit = run["summary"]["provenance"]["git"]["commit"]
    assert commit is None or commit in text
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
