"""HTML pages a person opens in a browser: the run's ``report.html``, the sweep's, the query's.

* :func:`write_run_page` — ``RUN/report.html``: the run's summary and figures, then one row per
  query, worst rank first, with its thumbnail (:func:`draw_query`) and its reference map frame.
* :func:`write_table_page` — a plain sortable table with links and images (``placechange-report
  --html``'s ``sweep_report.html``, ``placechange-query``'s ``index.html``).

The pages are static files: no CDN, no framework, they work opened from the file system. A
table is sorted by clicking its headers, or from the address (``report.html?sort=ap``, with
``&order=asc|desc``), by the few lines of :data:`SORT_JS`. A page only reads what the run
computed: the scores come in as a (Q, F) array, whatever scorer made them.
"""

from __future__ import annotations

import html
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from placechange_jax.names import KIND_RECALL, NUISANCE_SHARE, TOP_K
from placechange_jax.outputs.figures import TRUTH, _read
from placechange_jax.outputs.provenance import cpu_text
from placechange_jax.outputs.writers import head_text, rule_text, scorer_text
from placechange_jax.ranking import Rule, survivor_order
from placechange_jax.ranking.rule import USES
from placechange_jax.runtime.progress import track

__all__ = [
    "SORT_JS",
    "draw_query",
    "query_order",
    "sweep_figure",
    "write_query_index",
    "write_run_page",
    "write_table_page",
]

PAGE_DIR = "page"  # the run page's images, under the run dir
THUMB_WIDTH = 320  # pixels of a thumbnail's width (a narrower frame is enlarged to it)
GT = TRUTH  # BGR: ground truth (boxes, mask outline), green as in Fig. D
DROPPED = (255, 190, 90)  # BGR: features the nuisance filter dropped
HIT = (255, 255, 255)  # BGR: the first surviving feature inside a change (it gives the rank)
# Red (highest anomaly score) .. yellow (the k-th): OpenCV's autumn map, reversed.
_HEAT = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[:, None], cv2.COLORMAP_AUTUMN)[::-1, 0]
_HEAT = _HEAT.astype(np.int64)  # (256, 3) BGR, index 255 = red

# Plain JavaScript: sorts ``table.sortable``'s rows by the ``data-KEY`` of its rows when a header
# ``th[data-key=KEY]`` is clicked, or once from ``?sort=KEY&order=asc|desc``. Undefined values
# (NaN) go last; ties keep the page's order (``data-order``). The first direction of a header is
# its ``data-worst``: "high" sorts descending (worst rank first), anything else ascending.
SORT_JS = """
(function () {
  "use strict";
  var table = document.querySelector("table.sortable");
  if (!table) return;
  var body = table.tBodies[0];
  var heads = Array.prototype.slice.call(table.querySelectorAll("th[data-key]"));
  function value(row, key) {
    var v = parseFloat(row.getAttribute("data-" + key));
    return isNaN(v) ? null : v;
  }
  function worst(head) { return head.getAttribute("data-worst") === "high" ? -1 : 1; }
  function sortBy(key, dir) {
    var rows = Array.prototype.slice.call(body.rows);
    rows.sort(function (a, b) {
      var x = value(a, key), y = value(b, key);
      if (x !== y) {
        if (x === null) return 1;
        if (y === null) return -1;
        return dir * (x - y);
      }
      return value(a, "order") - value(b, "order");
    });
    rows.forEach(function (r) { body.appendChild(r); });
    heads.forEach(function (h) {
      if (h.getAttribute("data-key") === key) {
        h.setAttribute("aria-sort", dir > 0 ? "ascending" : "descending");
      } else {
        h.removeAttribute("aria-sort");
      }
    });
    table.setAttribute("data-sorted", key + " " + (dir > 0 ? "asc" : "desc"));
  }
  heads.forEach(function (h) {
    h.addEventListener("click", function () {
      var now = h.getAttribute("aria-sort");
      sortBy(h.getAttribute("data-key"), now ? (now === "ascending" ? -1 : 1) : worst(h));
    });
  });
  var query = new URLSearchParams(window.location.search);
  var key = query.get("sort"), order = query.get("order");
  var head = heads.filter(function (h) { return h.getAttribute("data-key") === key; })[0];
  if (head) sortBy(key, order === "asc" ? 1 : order === "desc" ? -1 : worst(head));
})();
"""

CSS = """
body { font: 14px/1.4 system-ui, sans-serif; margin: 1.5em; color: #222; background: #fff; }
h1 { font-size: 1.4em; margin: 0 0 .2em; } h2 { font-size: 1.15em; margin: 1.4em 0 .4em; }
table { border-collapse: collapse; } td, th { padding: 3px 8px; border-bottom: 1px solid #ddd;
  text-align: left; vertical-align: top; }
th { background: #f3f3f3; position: sticky; top: 0; }
th[data-key] { cursor: pointer; user-select: none; }
th[data-key]::after { content: " \\2195"; color: #999; }
th[aria-sort=ascending]::after { content: " \\2191"; color: #222; }
th[aria-sort=descending]::after { content: " \\2193"; color: #222; }
td.num { text-align: right; font-variant-numeric: tabular-nums; white-space: nowrap; }
td.num.wrap { white-space: normal; min-width: 5.5em; } td.name { min-width: 12em; max-width: 20em;
  overflow-wrap: anywhere; }
.wide { max-width: 100%; overflow-x: auto; } .wide th { position: static; }
.wide td, .wide th { padding: 3px 5px; }
td.img { padding: 2px; } td.img img { display: block; max-width: 480px; height: auto; }
td.nowrap { white-space: nowrap; }
.grid { display: flex; flex-wrap: wrap; gap: 0 2em; align-items: flex-start; }
.grid h2 { margin-top: .6em; } .grid p.small { max-width: 34em; }
details { margin: .8em 0; } summary { cursor: pointer; font-weight: 600; }
.figs figure { display: table; margin-bottom: .8em; min-width: 16em; }
.figs figcaption { display: table-caption; caption-side: bottom; }
.figs img { max-height: 150px; max-width: 480px; }
.kv td:first-child { font-weight: 600; white-space: nowrap; }
figure { margin: 0; } figcaption { color: #555; font-size: .9em; max-width: 60em; }
figure img { max-width: 100%; border: 1px solid #ccc; }
.miss { color: #b00; font-weight: 600; } .small { color: #666; font-size: .85em; }
.key span { display: inline-block; width: .9em; height: .9em; vertical-align: middle;
  margin: 0 .3em 0 1em; border: 1px solid #888; }
"""


# ----------------------------------------------------------------------------- HTML pieces


def _e(x: Any) -> str:
    return html.escape(str(x), quote=True)


def _num(v: Any, fmt: str = ".3f") -> str:
    """A number for a cell; an em dash where undefined (None / NaN)."""
    if v is None or (isinstance(v, float | np.floating) and not math.isfinite(v)):
        return "—"
    if isinstance(v, bool | np.bool_):
        return str(bool(v))
    if isinstance(v, int | np.integer):
        return f"{int(v):,}"
    return format(float(v), fmt)


def _attr(v: Any) -> str:
    """A row's sort value: the number, or ``nan`` (sorted last)."""
    try:
        f = float(v)
    except (TypeError, ValueError):
        return "nan"
    if not math.isfinite(f):
        return "nan"
    return str(int(f)) if f.is_integer() and abs(f) < 2**53 else repr(f)


def _kv_table(pairs: Sequence[tuple[str, Any]]) -> str:
    rows = "".join(f"<tr><td>{_e(k)}</td><td>{v}</td></tr>" for k, v in pairs)
    return f'<table class="kv">{rows}</table>'


def _page(title: str, body: str) -> str:
    return (
        '<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n'
        f"<title>{_e(title)}</title>\n<style>{CSS}</style>\n</head>\n<body>\n{body}\n"
        f"<script>{SORT_JS}</script>\n</body>\n</html>\n"
    )


def _img(src: str, alt: str, size: tuple[int, int] | None = None) -> str:
    wh = "" if size is None else f' width="{size[0]}" height="{size[1]}"'
    return f'<img src="{_e(src)}" alt="{_e(alt)}"{wh}>'


def write_table_page(
    path: Path,
    title: str,
    columns: Sequence[tuple[str, str | None, str]],
    rows: Sequence[Mapping[str, Any]],
    *,
    intro: str = "",
    after: str = "",
    scroll: bool = True,
) -> Path:
    """A page with one sortable table; returns ``path``.

    Args:
      path: the HTML file to write.
      title: the page's title and heading.
      columns: (header, sort key or None, worst: "high" | "low") per column.
      rows: per row ``cells`` (in column order: the cell's HTML, or (CSS class, HTML), e.g.
        ``("num", "12")`` right-aligned) and ``sort`` (key -> number, the row's ``data-KEY``).
      intro: HTML between the heading and the table; ``after``: HTML after it.
      scroll: the table scrolls sideways inside its own box when wider than the window (the
        page never does); False keeps its header row sticky while the page scrolls down (the
        run page, whose columns fit).
    """
    heads = "".join(
        f'<th data-key="{_e(k)}" data-worst="{_e(w)}">{_e(h)}</th>' if k else f"<th>{_e(h)}</th>"
        for h, k, w in columns
    )
    body_rows = []
    for i, r in enumerate(rows):
        data = " ".join(f'data-{_e(k)}="{_attr(v)}"' for k, v in r.get("sort", {}).items())
        cells = "".join(
            f'<td class="{c[0]}">{c[1]}</td>' if isinstance(c, tuple) else f"<td>{c}</td>"
            for c in r["cells"]
        )
        body_rows.append(f'<tr data-order="{i}" {data}>{cells}</tr>')
    table = (
        f'<table class="sortable" id="rows"><thead><tr>{heads}</tr></thead>\n<tbody>\n'
        + "\n".join(body_rows)
        + "\n</tbody></table>"
    )
    if scroll:
        table = f'<div class="wide">{table}</div>'
    text = _page(title, f"<h1>{_e(title)}</h1>\n{intro}\n{table}\n{after}")
    path = Path(path)
    path.write_text(text, encoding="utf-8")
    return path


# ----------------------------------------------------------------------------- thumbnails


def _thumb(img: np.ndarray, width: int) -> tuple[np.ndarray, float]:
    """``img`` at ``width`` pixels wide, its aspect ratio kept, and the scale applied (every
    overlay's positions are multiplied by it). A narrower frame is enlarged, so the overlays
    drawn at a fixed size in pixels stay apart on the tiny city's 160-pixel frames."""
    s = width / img.shape[1]
    size = (width, max(1, round(img.shape[0] * s)))
    how = cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
    return cv2.resize(img, size, interpolation=how), s


def draw_query(
    img: np.ndarray,
    xy: np.ndarray,
    mask: np.ndarray,
    keep: np.ndarray,
    anomaly: np.ndarray,
    inside: np.ndarray | None,
    boxes: np.ndarray,
    gt_mask: np.ndarray | None,
    *,
    top_k: int = 100,
    width: int = THUMB_WIDTH,
) -> np.ndarray:
    """A query's thumbnail: ground truth, dropped features, top-k survivors coloured by score.

    Args:
      img: (H, W, 3) the query image.
      xy: (F, 2) keypoints; mask / keep / inside: (F,) valid, surviving the nuisance filter,
        inside a change (None: unknown); anomaly: (F,) scores.
      boxes: (B, 4) true change boxes; gt_mask: (H, W) change mask (its outline is drawn
        instead of the boxes) or None.
      top_k: survivors drawn, coloured by their order of anomaly score (red the highest,
        yellow the k-th); width: the thumbnail's width in pixels.
    """
    out, s = _thumb(img, width)
    pts = np.rint(np.asarray(xy, np.float64) * s).astype(np.int64).tolist()  # (F,) [x, y]
    marks = out.copy()  # the dropped features, blended in at 60 %: apart, not in the way
    for j in np.flatnonzero(mask & ~keep):
        cv2.drawMarker(marks, pts[j], DROPPED, cv2.MARKER_TILTED_CROSS, 4, 1)
    out = cv2.addWeighted(marks, 0.6, out, 0.4, 0)
    if gt_mask is not None:
        small = cv2.resize(
            gt_mask.astype(np.uint8), out.shape[1::-1], interpolation=cv2.INTER_NEAREST
        )
        contours, _ = cv2.findContours(small, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(out, contours, -1, GT, 2, cv2.LINE_AA)
    else:
        for x0, y0, x1, y1 in np.rint(np.asarray(boxes) * s).astype(np.int64).tolist():
            cv2.rectangle(out, (x0, y0), (x1, y1), GT, 2)
    ranked = survivor_order(anomaly, keep)[: int(keep.sum())]  # survivors, best first
    top = ranked[:top_k]
    heat = 255 - np.arange(len(top)) * 255 // max(len(top) - 1, 1)  # 255 = the highest score
    for j, h in zip(top[::-1].tolist(), heat[::-1].tolist(), strict=True):  # the best on top
        cv2.circle(out, pts[j], 3, _HEAT[h].tolist(), 2, cv2.LINE_AA)
    if inside is not None:  # the first survivor inside a change: the one that gives the rank
        hit = ranked[np.asarray(inside)[ranked]]
        if len(hit):
            cv2.circle(out, pts[int(hit[0])], 7, HIT, 2, cv2.LINE_AA)
    return out


def query_order(result: Mapping[str, Any]) -> np.ndarray:
    """Queries worst first: misses first, then by rank descending, then by index."""
    rank = np.asarray(result["rank"])
    miss = np.asarray(result["miss"]).astype(bool)
    return np.lexsort((np.arange(len(rank)), -rank, -miss.astype(np.int64)))


def _rank_key(rank: Any, miss: Any) -> float:
    """A row's rank sort value: a miss sorts after every hit, whatever its rank."""
    return float(rank) + (1e9 if bool(miss) else 0.0)


# The rule's settings a run sweeps on its trained banks (experiment.KEY_sweep): axis labels.
SWEEPS = {"tn": "Tn (%)", "max_drop": "max_drop (share dropped at most)",
          "weight": "nuisance weight"}  # fmt: skip


def sweep_figure(summary: Mapping[str, Any], setting: str, path: Path) -> Path | None:
    """Mean rank against one setting of the rule over ``summary[f"{setting}_sweep"]`` (and the
    run's own value where its rule reads it); None if the sweep is empty.

    A sweep of a setting the run's rule ignores (Tn under the soft rule) says so in its title.
    """
    sweep = summary.get(f"{setting}_sweep") or {}
    if not sweep:
        return None
    points = {float(t): m["mean_rank"] for t, m in sweep.items() if m.get("mean_rank") is not None}
    rule = _rule(summary)
    reads = rule is not None and setting in USES[rule.drop]
    if reads and summary.get("mean_rank") is not None:
        points.setdefault(float(getattr(rule, setting)), summary["mean_rank"])
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    xs = sorted(points)
    fig, ax = plt.subplots(figsize=(4.2, 2.8))
    ax.plot(xs, [points[x] for x in xs], "o-")
    ax.set_xlabel(SWEEPS[setting])
    ax.set_ylabel("mean rank (lower is better)")
    if not reads and rule is not None:
        ax.set_title(f"drop={rule.drop}: {setting} plays no part", fontsize=9)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return Path(path)


# ----------------------------------------------------------------------------- the run page


METRICS = (
    ("n_queries", "queries", "d"), ("mean_rank", "mean rank (lower is better)", ".2f"),
    ("median_rank", "median rank", ".1f"), ("misses", "misses", "d"),
    ("mean_normalized_rank", "mean normalized rank", ".3f"), ("recall@1", "recall@1", ".3f"),
    ("recall@10", "recall@10", ".3f"), ("recall@100", "recall@100", ".3f"),
    ("mean_survivor_share", "mean survivor share", ".3f"),
    ("no_survivors", "queries with no survivor", "d"),
    ("n_no_positive", "queries with no feature in a change", "d"),
    ("mean_ap", "mean AP", ".3f"), ("mean_auroc", "mean AUROC", ".3f"),
    ("pixel_f1", "pixel F1", ".3f"), ("mean_query_pixel_f1", "mean query pixel F1", ".3f"),
    ("n_masked_queries", "queries with a mask", "d"),
)  # fmt: skip

FIGURES = {
    "fig_a_place.png": "Fig. A — frames of one discovered place.",
    "fig_c_nuisance.png": "Fig. C — the nuisance rule on the best-ranked query (each panel's "
    "title names it): kept (green) and dropped (red) features, at Tn = 10 / 30 / 50 % for the "
    "percent rule; the soft rule drops none: the top features by change score alone (red: "
    "moved down by the rule) and under it (yellow: moved up).",
    "fig_d_changes.png": "Fig. D — the best-ranked query's top-100 change features (red) and "
    "its true change boxes (green).",
}


# What each kind of box in ``summary["per_kind"]`` is (``evaluation.kinds``); another kind is
# shown by its name alone.
KINDS = {
    "added": "an object the map does not have",
    "moved": "a moved object, where it stands now",
    "moved_from": "where a moved object stood in the map",
    "removed": "where an object of the map is gone",
    "unknown": "a change of no stated kind",
}


def _metrics_html(summary: Mapping[str, Any]) -> str:
    """The metrics table; the chance level beside the mean AP where the summary has it."""
    chance = _num(summary.get("chance_ap"))  # "—" in a summary from before chance_ap
    beside = {"mean_ap": f" (chance {chance})"} if chance != "—" else {}
    pairs = [(label, _num(summary[k], f) + beside.get(k, ""))
             for k, label, f in METRICS if k in summary]  # fmt: skip
    if not beside or "mean_ap" not in summary:
        return _kv_table(pairs)
    note = (
        "<p class='small'>chance: the AP of a random ranking, the mean share of a query's "
        "features that lie inside a change.</p>"
    )
    return _kv_table(pairs) + note


def _failures_html(summary: Mapping[str, Any]) -> str:
    """Where the top of the ranking lands: recall@k of each kind's boxes and the share of the
    top-k on known nuisances (``evaluation.kinds.kind_metrics``); "" for a summary without them
    (one from before they were measured, or a dataset that states no kinds)."""
    per_kind = summary.get("per_kind") or {}
    if not per_kind and NUISANCE_SHARE not in summary:
        return ""
    parts = [f"<h2>Where the top {TOP_K} lands</h2>"]
    if per_kind:
        what = {k: f"<br><span class='small'>{_e(v)}</span>" for k, v in KINDS.items()}
        rows = "".join(
            f"<tr><td>{_e(kind)}{what.get(kind, '')}</td>"
            f"<td class='num'>{_num(m.get('n_boxes'))}</td>"
            f"<td class='num'>{_num(m.get(KIND_RECALL))}</td></tr>"
            for kind, m in per_kind.items()
        )
        parts.append(
            f"<table class='kinds'><thead><tr><th>kind of change</th><th>boxes</th>"
            f"<th>recall@{TOP_K}</th></tr></thead><tbody>{rows}</tbody></table>"
            f"<p class='small'>recall@{TOP_K}: the share of the kind's boxes with one of its "
            f"query's top {TOP_K} surviving features inside (higher is better).</p>"
        )
    if NUISANCE_SHARE in summary:
        share, n = summary[NUISANCE_SHARE], summary.get("n_nuisance_queries")
        if _num(share) == "—":
            text = "— no known nuisances: no query's frame marks any"
        else:
            over = "" if n is None else f", over the {_num(n)} queries that mark nuisances"
            text = f"<b>{_num(share)}</b>{_e(over)}"
        parts.append(
            f"<p>top {TOP_K} on known nuisances: {text}</p>"
            f"<p class='small'>the mean share of a query's top {TOP_K} surviving features that "
            "lie on what the dataset marks as a nuisance (trees, hedges: what looks new in every "
            "pass without being a change); lower is better.</p>"
        )
    return "<div>" + "".join(parts) + "</div>"


def _settings_html(summary: Mapping[str, Any]) -> str:
    def flat(v: Any) -> str:
        if isinstance(v, Mapping):
            return ", ".join(f"{k}={json.dumps(x)}" for k, x in v.items())
        return json.dumps(v)

    d = summary.get("dataset", {})
    dataset = ", ".join(f"{k}={json.dumps(v)}" for k, v in d.items() if v is not None)
    pairs = [("dataset", _e(dataset)), ("places", _e(summary.get("n_places")))]
    pairs += [(k, _e(flat(v))) for k, v in summary.get("settings", {}).items()]
    ex = summary.get("extractor", {})
    pairs += [(f"extractor {k}", _e(v)) for k, v in ex.items() if v]
    empty = summary.get("frames_without_features") or {}
    if empty.get("n"):
        pairs.append(("frames without features", _e(f"{empty['n']}: {', '.join(empty['images'])}")))
    return _kv_table(pairs)


def _settings_line(summary: Mapping[str, Any]) -> str:
    """The settings a reader asks for first, on one line."""
    s = summary.get("settings", {})
    n = s.get("nuisance", {})
    rule, nuis = _rule(summary), "off"
    if n.get("enabled"):
        how = rule.describe() if rule is not None else "percent"  # a summary from before the rules
        nuis = f"{how} positives={n.get('positives')} matcher={n.get('matcher')}"
    return (
        f"{summary.get('n_places')} places ({s.get('upd', {}).get('upd')}), nuisance {nuis}, "
        f"change scorer {scorer_text(s)}, head {head_text(s)}, "
        f"selection {s.get('selection', {}).get('name')}, "
        f"seed {s.get('seed')}"
    )


def _rule(summary: Mapping[str, Any]) -> Rule | None:
    """The run's nuisance rule, read from its summary's settings (None: no nuisance stage)."""
    n = summary.get("settings", {}).get("nuisance", {})
    return Rule.of_manifest(n) if n.get("enabled") and "drop" in n else None


def _provenance_line(summary: Mapping[str, Any]) -> str:
    git = summary.get("provenance", {}).get("git", {})
    commit = git.get("commit")
    if not commit:
        return "commit unknown"
    return f"commit {commit[:10]}" + (" (uncommitted changes)" if git.get("dirty") else "")


def _stages_html(summary: Mapping[str, Any]) -> str:
    seconds = summary.get("seconds", {})
    rss = summary.get("peak_rss_mib", {})
    rows = "".join(
        f"<tr><td>{_e(k)}</td><td class='num'>{v:.1f}</td>"
        f"<td class='num'>{rss.get(k, {}).get('self', float('nan')):,.0f}</td>"
        f"<td class='num'>{rss.get(k, {}).get('children', float('nan')):,.0f}</td></tr>"
        for k, v in seconds.items()
    )
    total = sum(seconds.values())
    banks = summary.get("bank_bytes", {})
    bank = ", ".join(f"{k} {v / 1024:,.1f} KiB" for k, v in banks.items() if v)
    return (
        "<table><thead><tr><th>stage</th><th>seconds</th><th>peak RSS MiB (self)</th>"
        f"<th>(children)</th></tr></thead><tbody>{rows}"
        f"<tr><td><b>total</b></td><td class='num'><b>{total:.1f}</b></td><td></td><td></td></tr>"
        f"</tbody></table><p class='small'>bank bytes: {_e(bank)}; this page is written after "
        "these stages (its own seconds are the <code>page</code> entry of summary.json)</p>"
    )


def _provenance_html(summary: Mapping[str, Any]) -> str:
    p = summary.get("provenance", {})
    git = p.get("git", {})
    commit = git.get("commit")
    state = (
        f"{commit}{' (uncommitted changes)' if git.get('dirty') else ''}"
        if commit
        else f"unknown: {git.get('error', '')}"
    )
    versions = ", ".join(f"{k} {v}" for k, v in p.get("versions", {}).items())
    devices = ", ".join(
        f"{d.get('count')} × {d.get('kind')}" for d in p.get("devices") or [] if isinstance(d, dict)
    )
    pairs = [("git commit", _e(state)), ("versions", _e(versions)), ("devices", _e(devices)),
             ("cpu", _e(cpu_text(p.get("cpu") or {})))]  # fmt: skip
    return _kv_table(pairs)


def _figures_html(out: Path, summary: Mapping[str, Any], sweeps: dict[str, Path]) -> str:
    shown = [(n, FIGURES.get(n, n)) for n in summary.get("figures", []) if (out / n).is_file()]
    for setting, path in sweeps.items():
        name = SWEEPS[setting].split(" (")[0]
        shown.append((str(path.relative_to(out)), f"The {name} sweep (experiment.{setting}_sweep)"
                      f" on the same banks: mean rank against {name}."))  # fmt: skip
    figs = [
        f'<figure><a href="{_e(n)}">{_img(n, n)}</a><figcaption>{_e(c)}</figcaption></figure>'
        for n, c in shown
    ]
    return '<div class="grid figs">' + "".join(figs) + "</div>" if figs else "<p>none</p>"


def write_run_page(
    out: Path,
    summary: Mapping[str, Any],
    seq: Any,
    place_of_frame: np.ndarray,
    batch: Any,
    anomaly: Any,
    result: Mapping[str, Any],
    *,
    top_k: int = 100,
) -> Path:
    """Writes ``out/report.html`` and its images under ``out/page/``; returns the page's path.

    The page: the summary (metrics, settings, seconds and peak RSS per stage, provenance), Figs.
    A / C / D and the sweeps of the rule's settings, then one row per query, worst rank first,
    with its thumbnail (top-k surviving features coloured by anomaly score, the dropped ones
    marked apart, the ground truth; as wide as :data:`THUMB_WIDTH` whatever the frame's width,
    every overlay scaled with it; JPEG files drawn with OpenCV) and its reference map frame.

    Args:
      out: the run directory (the figures named in ``summary["figures"]`` are embedded).
      summary: the run's summary (``summary.json``'s content so far).
      seq: the sequence (``path(frame)`` of every frame).
      place_of_frame: (N,) place of every frame (-1 outside the map).
      batch: the query batch (``evaluation.QueryBatch``: frames, refs, place, mask, xy, boxes,
        inside, gt_masks).
      anomaly: (Q, F) anomaly scores, any scorer's.
      result: ``evaluation.evaluate_queries`` at the run's Tn (keep, rank, miss, n_kept, ap,
        auroc, pixel_f1).
      top_k: survivors drawn per query.
    """
    out = Path(out)
    (out / PAGE_DIR).mkdir(parents=True, exist_ok=True)
    anomaly = np.asarray(anomaly)
    keep, mask = np.asarray(result["keep"]), np.asarray(batch.mask)
    rank, miss = np.asarray(result["rank"]), np.asarray(result["miss"]).astype(bool)
    n_q = len(batch.frames)
    nan = np.full(n_q, np.nan)
    ap, auroc = np.asarray(result.get("ap", nan)), np.asarray(result.get("auroc", nan))
    pf1 = np.asarray(result.get("pixel_f1", nan))
    with_masks = any(m is not None for m in batch.gt_masks)
    refs_done: dict[int, tuple[str, tuple[int, int]]] = {}
    rows = []
    order = query_order(result)
    for q in track(order, "report.html: queries", total=n_q):
        frame, ref, place = int(batch.frames[q]), int(batch.refs[q]), int(batch.place[q])
        inside = None if batch.inside is None else np.asarray(batch.inside[q])
        gt_mask = batch.gt_masks[q] if batch.gt_masks else None
        boxes = np.asarray(batch.boxes[q])[np.asarray(batch.box_mask[q])]
        thumb = draw_query(_read(seq.path(frame)), np.asarray(batch.xy[q]), mask[q], keep[q],
                           anomaly[q], inside, boxes, gt_mask, top_k=top_k)  # fmt: skip
        q_src = f"{PAGE_DIR}/q_{frame:04d}.jpg"
        cv2.imwrite(str(out / q_src), thumb, [cv2.IMWRITE_JPEG_QUALITY, 85])
        if ref not in refs_done:
            r_img, _ = _thumb(_read(seq.path(ref)), THUMB_WIDTH)
            r_src = f"{PAGE_DIR}/r_{ref:04d}.jpg"
            cv2.imwrite(str(out / r_src), r_img, [cv2.IMWRITE_JPEG_QUALITY, 85])
            refs_done[ref] = (r_src, (r_img.shape[1], r_img.shape[0]))
        r_src, r_size = refs_done[ref]
        ref_place = int(place_of_frame[ref]) if 0 <= ref < len(place_of_frame) else -1
        n_feat, n_kept = int(mask[q].sum()), int(result["n_kept"][q])
        rank_cell = f"{int(rank[q])}"
        if miss[q] and inside is not None and not (inside & mask[q]).any():
            rank_cell = f"<span class='small'>no feature in a change</span> ({int(rank[q])})"
        elif miss[q]:
            rank_cell = f'<span class="miss">miss</span> ({int(rank[q])})'
        ref_note = f"ref frame {ref}, place {ref_place}"
        if ref_place != place:
            ref_note += f"; scored by place {place}"
        cells = [
            f"{frame}<br><span class='small'>{_e(Path(str(seq.images[frame])).name)}</span>",
            ("img", f'<a href="{q_src}">{_img(q_src, f"query {frame}", thumb.shape[1::-1])}</a>'),
            ("img", f'<a href="{r_src}">{_img(r_src, f"reference {ref}", r_size)}</a>'
                    f"<span class='small'>{_e(ref_note)}</span>"),
            ("num", str(place)),
            ("num", rank_cell),
            ("num", _num(ap[q])),
            ("num", _num(auroc[q])),
            ("num", f"{n_kept:,} / {n_feat:,}"),
        ] + ([("num", _num(pf1[q]))] if with_masks else [])  # fmt: skip
        sort = {"frame": frame, "place": place, "rank": _rank_key(rank[q], miss[q]),
                "ap": ap[q], "auroc": auroc[q], "survivors": n_kept}  # fmt: skip
        rows.append({"cells": cells, "sort": sort})
    sweeps = {k: sweep_figure(summary, k, out / PAGE_DIR / f"{k}_sweep.png") for k in SWEEPS}
    sweeps = {k: p for k, p in sweeps.items() if p is not None}
    columns = [
        ("query frame", "frame", "low"), ("query: top-k survivors, dropped, truth", None, ""),
        ("reference map frame", None, ""), ("place", "place", "low"),
        ("rank", "rank", "high"), ("AP", "ap", "low"), ("AUROC", "auroc", "low"),
        ("survivors / features", "survivors", "low"),
    ] + ([("pixel F1", None, "")] if with_masks else [])  # fmt: skip
    d = summary.get("dataset", {})
    legend = (
        '<p class="key">'
        f'<span style="background:#ff0000"></span>top-{top_k} survivors by anomaly score, '
        'red = the highest … <span style="background:#ffff00"></span>the k-th'
        '<span style="background:#ffffff;border-radius:50%"></span>the first surviving '
        "feature inside a change (it gives the rank)"
        f'<span style="background:#5abeff"></span>dropped by the nuisance filter'
        f'<span style="background:#3ce63c"></span>ground truth (boxes, or the mask\'s outline)'
        "</p><p class='small'>Rows: worst rank first (a miss before every hit). Click a header "
        "to sort, or open <code>report.html?sort=ap</code> (rank, ap, auroc, place, frame, "
        "survivors; <code>&amp;order=asc|desc</code>).</p>"
    )
    intro = (
        f"<p class='small'>{_e(d.get('name', ''))} · {_e(summary.get('output_dir', ''))}</p>"
        '<div class="grid">'
        f"<div><h2>Metrics</h2>{_metrics_html(summary)}</div>"
        f"{_failures_html(summary)}"
        f"<div><h2>Seconds and peak RSS per stage</h2>{_stages_html(summary)}</div></div>"
        f"<details><summary>Settings: {_e(_settings_line(summary))}</summary>"
        f"{_settings_html(summary)}</details>"
        f"<details><summary>Provenance: {_e(_provenance_line(summary))}</summary>"
        f"{_provenance_html(summary)}</details>"
        f"<h2>Figures</h2>{_figures_html(out, summary, sweeps)}"
        f"<h2>Queries ({n_q})</h2>{legend}"
    )
    title = f"placechange — {d.get('sequence', '')}"
    return write_table_page(out / "report.html", title, columns, rows, intro=intro, scroll=False)


# ----------------------------------------------------------------------------- the query page


def write_query_index(
    path: Path, result: Mapping[str, Any], scores: Mapping[str, np.ndarray], top: int = 5
) -> Path:
    """``placechange-query``'s ``index.html``: one row per image, its PNG, place, top changes.

    Args:
      path: the HTML file (beside the PNGs it shows).
      result: the query's ``query.json`` content (``images``: image, place, how, distance,
        n_features, n_kept, png per image; ``bank``, ``version``; the rule's ``drop``, ``tn``,
        ``max_drop``, ``weight``).
      scores: (Q, F) ``rank`` (1-based among survivors, 0 where dropped), ``xy`` (Q, F, 2),
        ``score`` (what the survivors were ranked by: the rank's order) and ``nuisance`` (NaN
        without a nuisance predictor).
      top: changes listed per image, best first, with the score that ranked them.
    """
    rule = Rule.of_manifest(dict(result))
    if np.isnan(np.asarray(scores["nuisance"], np.float64)).all():
        nuisance = "off (the bank has no nuisance predictor)"
    else:
        nuisance = rule_text(rule)
    what = "change score"
    if rule.drop == "soft" and not nuisance.startswith("off"):
        what = f"score (change − {rule.weight:g} × nuisance, standardised)"
    rows = []
    for i, r in enumerate(result["images"]):
        rank = np.asarray(scores["rank"][i])
        best = np.flatnonzero((rank > 0) & (rank <= top))
        best = best[np.argsort(rank[best])]
        changes = (
            "<br>".join(
                f"{int(rank[j])}: ({scores['xy'][i, j, 0]:.0f}, {scores['xy'][i, j, 1]:.0f}) "
                f"{scores['score'][i, j]:.3g}"
                for j in best
            )
            or "<span class='miss'>no feature kept</span>"
        )
        png = r.get("png")
        cells = [
            f"{i}<br><span class='small'>{_e(r['image'])}</span>",
            ("img", f'<a href="{_e(png)}">{_img(png, Path(r["image"]).name)}</a>' if png else "—"),
            ("num", str(r["place"])),
            f"{_e(r['how'])}<br><span class='small'>distance {r['distance']:.3g}</span>",
            ("num", f"{r['n_kept']:,} / {r['n_features']:,}"),
            ("nowrap", changes),
        ]
        rows.append({"cells": cells, "sort": {"image": i, "place": r["place"],
                                              "kept": r["n_kept"]}})  # fmt: skip
    columns = [("image", "image", "low"), ("top changes drawn", None, ""),
               ("place", "place", "low"), ("selected by", None, ""),
               ("kept / features", "kept", "low"), (f"top {top} changes: rank (x, y) {what}", None, "")]  # fmt: skip
    intro = (
        f"<p class='small'>bank {_e(result.get('bank', ''))} (version "
        f"{_e(result.get('version', ''))}), nuisance {_e(nuisance)}; every feature in "
        "changes.csv, every image in query.json.</p>"
    )
    return write_table_page(path, "placechange-query", columns, rows, intro=intro)
