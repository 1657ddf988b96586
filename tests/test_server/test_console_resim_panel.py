"""The panel's account of a re-simulation (`server.web.sessions_panel.resim_text`): a markdown
table, as viser renders it (GitHub-flavoured: a bare | ends a cell), that shows both
runs' numbers, forces included."""

from __future__ import annotations

import re
from pathlib import Path

from support.sessions import scripted_session

from server.web.sessions_panel import resim_text
from sessions.resim import metrics, resimulate

# A GFM table cell ends at a | that no backslash escapes.
_CELL_END = re.compile(r"(?<!\\)\|")


def table_rows(markdown: str) -> list[list[str]]:
    """The cells of each table row (lines starting with |), unescaped."""
    rows = []
    for line in markdown.splitlines():
        if line.startswith("|"):
            cells = _CELL_END.split(line.strip())[1:-1]
            rows.append([cell.strip().replace("\\|", "|") for cell in cells])
    return rows


def test_the_comparison_table_shows_every_metric_of_both_runs(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    scripted_session(path)
    result = metrics(resimulate(path, strategy="fixed", overrides=["beta_mN=50"]))
    markdown = resim_text({"status": "done", "session": "run", **result})
    rows = table_rows(markdown)
    assert all(len(row) == 3 for row in rows), rows  # label, recorded, re-run
    by_label = {row[0]: row[1:] for row in rows[2:]}  # after the header and its rule
    original, rerun = result["original"], result["rerun"]
    assert by_label["mean |tau| (mN)"] == [f"{original['mean_force_mN']:.0f}",
                                           f"{rerun['mean_force_mN']:.0f}"]
    assert by_label["peak |tau| (mN)"] == [f"{original['peak_force_mN']:.0f}",
                                           f"{rerun['peak_force_mN']:.0f}"]
    assert by_label["strategy"] == ["adaptive", "fixed"]
    assert markdown.splitlines()[0] == "**Re-run of run** (beta_mN=50, strategy=fixed)"
