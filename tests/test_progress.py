"""runtime.progress: counts on a terminal's stderr, nothing in a log or a pipe, nesting is safe."""

from __future__ import annotations

import io
import sys

from placechange_jax.runtime import progress


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_quiet_when_stderr_is_not_a_terminal(capsys):
    assert not progress.shown()
    assert list(progress.track(range(5), "items")) == [0, 1, 2, 3, 4]
    with progress.progress_bar("rows", 10, unit="rows") as advance:
        advance(4)
        advance()
    out = capsys.readouterr()
    assert out.out == "" and out.err == ""


def test_counts_on_a_terminal_and_nested_bars_stay_quiet(monkeypatch):
    term = _Terminal()
    monkeypatch.setattr(sys, "stderr", term)
    assert progress.shown() and not progress.shown(enabled=False)
    items = []
    for i in progress.track(range(3), "outer bank chunks"):
        items += list(progress.track(range(2), "inner"))  # a bar inside a live bar
        items.append(i)
    assert items == [0, 1, 0, 0, 1, 1, 0, 1, 2]
    assert "outer bank chunks" in term.getvalue() and "3/3" in term.getvalue()
    before = len(term.getvalue())
    list(progress.track(range(3), "off", enabled=False))
    assert len(term.getvalue()) == before
