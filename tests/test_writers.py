"""What a run writes besides its bank: queries.csv (whole or not at all, the same bytes as a plain
csv writer) and the console summary (the change scorer, the rule's weight, "1 miss")."""

from __future__ import annotations

import ast
import csv
import io
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from placechange_jax.config import NuisanceConfig
from placechange_jax.outputs import writers

OUTPUTS = Path(writers.__file__).parent


def _batch_and_result(n: int = 4):
    rng = np.random.default_rng(0)
    batch = SimpleNamespace(frames=np.arange(10, 10 + n), refs=np.arange(n),
                            place=np.arange(n) % 2, mask=rng.random((n, 30)) < 0.8)  # fmt: skip
    result = {"n_kept": np.full(n, 20), "rank": np.arange(1, n + 1), "miss": np.arange(n) == 2,
              "ap": np.r_[rng.random(n - 1), np.nan], "auroc": rng.random(n),
              "pixel_f1": np.full(n, np.nan),
              "top10_nuisance_share": np.r_[np.nan, rng.random(n - 1)]}  # fmt: skip
    images = [f"img_{i:03d}.png" for i in range(10 + n)]
    return images, batch, result


def _reference_csv(images, batch, result) -> bytes:
    """queries.csv as a plain csv.writer writes it: the bytes the run wrote before."""
    f = io.StringIO(newline="")
    w = csv.writer(f)
    w.writerow(writers.QUERY_COLUMNS)
    for i, q in enumerate(batch.frames):
        cells = [result[k][i] for k in ("ap", "auroc", "pixel_f1", "top10_nuisance_share")]
        w.writerow([int(q), images[int(q)], int(batch.refs[i]), int(batch.place[i]),
                    int(batch.mask[i].sum()), int(result["n_kept"][i]), int(result["rank"][i]),
                    int(result["miss"][i]),
                    *(f"{float(v):.6g}" if np.isfinite(v) else "" for v in cells)])  # fmt: skip
    return f.getvalue().encode()


def test_queries_csv_is_written_whole_or_not_at_all(tmp_path):
    images, batch, result = _batch_and_result()
    path = tmp_path / "queries.csv"
    writers.write_queries_csv(path, images, batch, result)
    assert path.read_bytes() == _reference_csv(images, batch, result)  # results do not move
    first = path.read_bytes()

    class Killed(Exception):
        pass

    class Dies:  # a rank column that fails at its third query: a run killed mid-write
        def __getitem__(self, i):
            if i == 2:
                raise Killed
            return i + 1

    with pytest.raises(Killed):
        writers.write_queries_csv(path, images, batch, {**result, "rank": Dies()})
    assert path.read_bytes() == first  # the last complete file, not two and a half rows
    assert sorted(p.name for p in tmp_path.iterdir()) == ["queries.csv"]  # no temporary left


def _summary(**settings) -> dict:
    nuisance = {"enabled": True, "drop": "soft", "tn": 30.0, "max_drop": 0.7, "weight": 0.25}
    return {"dataset": {"sequence": "city"}, "n_places": 6, "n_queries": 3, "mean_rank": 2.0,
            "settings": {"upd": {"upd": "baseline"}, "nuisance": nuisance,
                         "selection": {"name": "pose"}, **settings},
            "median_rank": 2.0, "misses": 1, "recall@1": 0.5, "recall@10": 1.0,
            "recall@100": 1.0, "mean_survivor_share": 1.0, "no_survivors": 1,
            "seconds": {"dataset": 1.0}, "peak_rss_mib": {"dataset": {"self": 100.0}},
            "output_dir": "/x", "nuisance_matched_fraction": 0.5}  # fmt: skip


@pytest.mark.parametrize(
    ("anomaly", "shown"),
    [({"scorer": "memory", "k": 1, "coreset": 1.0, "scope": "place", "projection": "none"},
      "memory (k 1, coreset 1.0, scope place)"),
     ({"scorer": "memory", "k": 3, "coreset": 1.0, "scope": "place", "projection": "learned"},
      "memory, learned metric (k 3"),
     ({"scorer": "fused", "mining": "other_places", "k": 1}, "fused: svm (mining other_places"),
     ({"scorer": "svm", "mining": "farthest"}, "svm (mining farthest")],
)  # fmt: skip
def test_console_summary_names_the_scorer_and_counts_in_words(capsys, anomaly, shown):
    writers.console.width = 200  # one line per row
    writers.print_summary(_summary(anomaly=anomaly))
    out = capsys.readouterr().err
    line = next(ln for ln in out.splitlines() if "change scorer" in ln)
    assert shown in line, line
    assert "(1 miss;" in out and "1 misses" not in out
    assert "1 query kept none" in out
    assert "change - 0.25 x nuisance" in out  # the run's weight, read from its summary


def test_a_summary_without_a_weight_gets_the_configs_default():
    s = _summary()
    del s["settings"]["nuisance"]["weight"]
    assert f"change - {NuisanceConfig.weight:g} x nuisance" in writers.nuisance_rule(s)


def test_no_output_module_retypes_a_rule_setting():
    # the soft rule's weight was typed as 0.5 in page.py and writers.py: a default lives in the
    # config once (ranking.Rule reads a summary's or a bank's missing key)
    found = []
    for path in sorted(OUTPUTS.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
                    and node.func.attr == "get" and len(node.args) == 2
                    and isinstance(node.args[0], ast.Constant)
                    and node.args[0].value in ("weight", "tn", "max_drop")
                    and isinstance(node.args[1], ast.Constant)):  # fmt: skip
                found.append(f"{path.name}:{node.lineno}")
    assert found == []


def test_console_counts_the_queries_with_nothing_to_find_apart(capsys):
    writers.console.width = 200
    writers.print_summary({**_summary(anomaly={"scorer": "memory"}), "misses": 0,
                           "n_no_positive": 1})  # fmt: skip
    out = capsys.readouterr().err
    assert "(0 misses, 1 query with no feature in a change;" in out
