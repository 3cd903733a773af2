"""The comparison report reads at a glance: Table 1 fits a 1400 px window with no cell over two
lines, one colour per variant everywhere, legends beside the data, far-off bars cut and
labelled, training curves only where something was logged (whole epochs, units on the axes)."""
from __future__ import annotations

import functools
import html as htmllib
import itertools
import re
import shutil
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from n2n.analysis import report as rep
from n2n.analysis.plots import (GT_COLOUR, legend_outside, metric_bars, new_figure, training_curves_figure,
                                variant_colours)
from n2n.analysis.table import ResultRow, build_table

SCENARIOS = ("crowd", "frontal_approach", "human_following", "narrow_passageway", "intersection", "all")
# the demo's variants and a few longer names; NoMaD's 3 m errors are the widest figures a table holds
VARIANTS = ("narrate2nav", "no_text", "fusion_grouped", "fusion_late_xattn", "gnm", "vint", "nomad", "citywalker")


@functools.lru_cache(maxsize=1)  # read-only in the tests; its seeds-to-resolve take ~3 s to compute
def wide_table():
    """Eight variants x six scenarios x three seeds, every variant marked † and ‡, a reference:
    the widest Table 1 the report has to lay out."""
    from n2n.analysis.table import UnitValues

    rng = np.random.default_rng(0)
    rows, units = [], {}
    for v, seed, scen in itertools.product(VARIANTS, ("0", "1", "2"), SCENARIOS):
        scale = 10.0 if v == "nomad" else 1.0
        metrics = {"aoe": rng.uniform(0, 3), "ade": scale * rng.uniform(0.1, 1.2),
                   "fde": scale * rng.uniform(0.2, 2.4), "collision": rng.uniform(0, 1)}
        rows.append(ResultRow(v, seed, scen, metrics, 40, "", {"converged": False, "steps": 640, "samples": 40240,
                                                                "train_seconds": 393.6, "train_gflop": 5193.5}))
        for m, x in metrics.items():  # four test trajectories of 10 windows around the row's mean
            spread = rng.normal(0, 0.2 * x, 4)
            units[(v, seed, scen, m)] = UnitValues(np.array(["t0", "t1", "t2", "t3"]), x + spread - spread.mean(),
                                                   np.full(4, 10))
    table = build_table(rows, reference="narrate2nav", units=units)
    for v in VARIANTS:
        table.random_frozen[v] = [f"{v}-s0: model.vision"]
    return table


def write_wide_report(tmp_path) -> Path:
    table = wide_table()
    return rep.write_report(table, tmp_path, {}, ["a note"], ["conventions"], ["bold: the best"])


# ----------------------------------------------------------------------------- the table layout

@dataclass
class Cell:
    lines: list[tuple[str, int]]      # (text, font px) per line it must show
    breaks: list[str] = field(default_factory=list)  # a header's parts it may break between
    extra_px: float = 0.0             # the colour swatch before a method's name


def parse_tables(page: str) -> list[list[list[Cell]]]:
    """Tables -> rows -> cells of the report as this module writes them (<br> the only line
    break in a cell, <wbr> the only break point in a header)."""
    swatch = rep.TABLE_FONT_PX * 1.2  # .sw: 0.8em wide plus a 0.4em margin
    tables = []
    for body in re.findall(r"<table[^>]*>(.*?)</table>", page, re.S):
        rows = []
        for tr in re.findall(r"<tr>(.*?)</tr>", body, re.S):
            cells = []
            for tag, inner in re.findall(r"<(t[hd])[^>]*>(.*?)</t[hd]>", tr, re.S):
                text = lambda s: htmllib.unescape(re.sub(r"<[^>]+>", "", s))
                lines = [(text(part), 11 if "<small>" in part else rep.TABLE_FONT_PX) for part in inner.split("<br>")]
                parts = [text(p) for p in inner.split("<wbr>")] if tag == "th" else []
                cells.append(Cell(lines, parts, swatch if "class=sw" in inner else 0.0))
            rows.append(cells)
        tables.append(rows)
    return tables


@functools.lru_cache(maxsize=None)
def text_px(text: str, size_px: int) -> float:
    """The advance width of ``text`` in DejaVu Sans (the report's table font) at ``size_px``."""
    from matplotlib import font_manager, ft2font

    font = ft2font.FT2Font(font_manager.findfont("DejaVu Sans"))
    font.set_size(size_px, 72)  # at 72 dpi a point is a pixel
    font.set_text(text, 0.0)
    return font.get_width_height()[0] / 64


def table_width_px(rows: list[list[Cell]]) -> float:
    columns: dict[int, float] = {}
    for row in rows:
        for i, cell in enumerate(row):
            if cell.breaks:  # a header may break at its <wbr>: its widest part sets the column
                need = max(text_px(p, rep.TABLE_FONT_PX) for p in cell.breaks)
            else:
                need = max(text_px(t, px) for t, px in cell.lines) + cell.extra_px
            columns[i] = max(columns.get(i, 0.0), need)
    return sum(w + 2 * rep.CELL_PAD_PX + 1 for w in columns.values()) + 1


def test_table1_fits_a_1400px_window_with_no_cell_over_two_lines(tmp_path):
    page = write_wide_report(tmp_path).read_text()
    tables = parse_tables(page)
    assert len(tables) >= 3 + 1 + 1 + 3  # AOE, ADE, FDE; training; collision; the paired AOE, ADE, FDE
    assert "white-space: nowrap" in page  # a cell breaks only at its <br>
    body_px = rep.PAGE_WIDTH_PX - 2 * rep.BODY_MARGIN_PX - 17  # a 1400 px window less a scrollbar
    for rows in tables:
        width = table_width_px(rows)
        assert width <= body_px, (width, [c.lines for c in rows[0]])
        for cell in (c for row in rows for c in row):
            assert len(cell.lines) <= 2 and len(cell.breaks) <= 2, cell
    # the figures are all there: mean ± std on one line, the interval on the second
    assert re.search(r"<span class=m>\d+\.\d{3} ± \d+\.\d{3}</span><br><small>\[\d+\.\d{3}, \d+\.\d{3}\]</small>",
                     page)
    assert re.search(r"<span class=m>[+-]\d+\.\d{3}( \*| n[≈>]\d+)</span><br><small>\[", page)


def test_the_measure_fails_a_table_that_would_not_fit(tmp_path):
    """The old layout (one table, scenario x metric columns, one-line cells) is 2000+ px."""
    table = wide_table()
    cells = [[Cell([(table.cell(v, s, m).text(), rep.TABLE_FONT_PX)]) for s in SCENARIOS for m in ("aoe", "ade", "fde")]
             for v in VARIANTS]
    assert table_width_px(cells) > 2000


CHROMIUM = next((b for b in ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
                 if shutil.which(b)), None)
MEASURE = """<script>
const cells = [...document.querySelectorAll('td, th')];
const lines = c => Math.round((c.clientHeight - 6) / parseFloat(getComputedStyle(c).lineHeight));
document.body.setAttribute('data-layout', JSON.stringify({
  scroll: document.documentElement.scrollWidth, client: document.documentElement.clientWidth,
  lines: Math.max(...cells.map(lines))}));
</script></body>"""


@pytest.mark.skipif(CHROMIUM is None, reason="no Chromium on this machine (the layout is measured above)")
def test_table1_in_headless_chromium_at_1400px(tmp_path):
    import json

    page = write_wide_report(tmp_path)
    page.write_text(page.read_text().replace("</body>", MEASURE))
    dom = subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--window-size=1400,1000",
                          "--virtual-time-budget=3000", "--dump-dom", page.as_uri()],
                         capture_output=True, text=True, timeout=120).stdout
    layout = json.loads(htmllib.unescape(re.search(r"data-layout=\"([^\"]+)\"", dom).group(1)))
    assert layout["scroll"] <= layout["client"], layout
    assert layout["lines"] <= 2, layout


def test_one_name_per_scenario_and_one_meaning_per_mark(tmp_path):
    page = write_wide_report(tmp_path).read_text()
    assert page.count("Navigation in Crowds") == 1  # the one line naming the ids as the paper does
    assert "crowd = Navigation in Crowds" in page and "<th>narrow_<wbr>passageway</th>" in page
    table = wide_table()
    # '*' marks only a paired interval that excludes zero; the best is bold (• in the terminal)
    assert all(not table.cell(v, s, m).text().endswith("*") for v in VARIANTS for s in SCENARIOS for m in ("ade",))
    from n2n.analysis.compare import summary_text, terminal_tables

    best = terminal_tables(table, ["ade"])
    assert "*" not in best and ("•" in best) == any(m == "ade" for _, _, m in table.best)
    summary = summary_text(table)
    assert "crowd" not in summary and "ΔADE vs narrate2nav" in summary


# ----------------------------------------------------------------------------- plots

def test_every_variant_has_a_colour_of_its_own_distinct_from_the_truth_and_the_pedestrians():
    from matplotlib.colors import to_rgb

    names = [f"v{i}" for i in range(16)]
    colours = variant_colours(names)
    rgb = [np.array(to_rgb(c)) for c in colours.values()]
    assert len(set(colours.values())) == 16
    assert min(np.linalg.norm(a - b) for a, b in itertools.combinations(rgb, 2)) > 0.2
    others = [np.array(to_rgb(c)) for c in (GT_COLOUR, "tab:green", "0.55", "#ff00ff")]  # truth, people, past, pred
    assert min(np.linalg.norm(a - b) for a in rgb for b in others) > 0.2
    assert variant_colours(["a", "b"])["b"] == variant_colours(["a", "b", "c"])["b"]  # by the table's order


def _bars(means):
    fig = new_figure(8, 3)
    ax = fig.add_subplot(1, 1, 1)
    stds = {v: {s: 0.01 for s in row} for v, row in means.items()}
    cut = metric_bars(means, stds, list(next(iter(means.values()))), "ade", ax, unit="m")
    return fig, ax, cut


def test_a_far_off_bar_is_cut_and_labelled_so_the_others_stay_readable():
    means = {"n2n": {"crowd": 0.3, "all": 0.4}, "gnm": {"crowd": 0.5, "all": 0.6}, "nomad": {"crowd": 3.1, "all": 2.9}}
    fig, ax, cut = _bars(means)
    assert cut == ["nomad"]
    top = ax.get_ylim()[1]
    assert 0.6 < top < 1.0  # the ordinary bars fill most of the axis
    labels = {t.get_text() for t in ax.texts}
    assert {"3.10", "2.90"} <= labels
    fig, ax, cut = _bars({"n2n": {"crowd": 0.3}, "gnm": {"crowd": 0.5}, "vint": {"crowd": 0.7}})
    assert cut == [] and not ax.texts


def test_the_legend_sits_beside_the_data():
    means = {v: {"crowd": 0.3 + 0.1 * i, "all": 0.4} for i, v in enumerate(VARIANTS)}
    fig, ax, _ = _bars(means)
    handles, labels = ax.get_legend_handles_labels()
    legend_outside(fig, handles, labels, 1.5)
    renderer = fig.canvas.get_renderer()
    fig.canvas.draw()
    box = fig.legends[0].get_window_extent(renderer)
    assert not box.overlaps(ax.get_window_extent(renderer))


def _log(epochs, **cols):
    out = {"epoch": [float(e) for e in epochs]}
    out.update({k: [float(x) for x in v] for k, v in cols.items()})
    return out


def test_training_curves_have_no_empty_panels_whole_epochs_and_units():
    nan = float("nan")
    logs = {"pretrain": {"n2n s0": _log([0, 0, 1, 1], **{"train/loss": [2, nan, 1, nan], "val/loss": [nan, 3, nan, 2]})},
            "finetune": {"n2n s0": _log([0, 0, 1, 1, 2, 2], **{"train/loss": [2, nan, 1, nan, 0.5, nan],
                                                                "val/ade": [nan, 0.9, nan, 0.6, nan, 0.5]})},
            "eval": {"n2n s0": _log([0], **{"eval/all/ade": [0.4]})}}  # logs no curve: no row
    fig = training_curves_figure(logs, distance_units={"finetune": "m"})
    axes = fig.axes
    assert [a.get_title() for a in axes] == ["pretrain: train/loss", "pretrain: val/loss", "finetune: train/loss",
                                             "finetune: val/ade"]
    assert not any(t.get_text() == "not logged" for a in axes for t in a.texts)
    fig.canvas.draw()
    for ax in axes:
        ticks = [t for t in ax.get_xticks() if ax.get_xlim()[0] <= t <= ax.get_xlim()[1]]
        assert ticks and all(float(t).is_integer() for t in ticks), ticks
        assert re.search(r"\((m|a\.u\.)\)$", ax.get_ylabel()), ax.get_ylabel()
    assert axes[3].get_ylabel() == "val ADE (m)"
    assert training_curves_figure({"eval": logs["eval"]}) is None


def test_curve_units_follow_the_stage_config(tmp_path):
    @dataclass
    class Run:
        stages: dict

    for name, normalise in (("a", True), ("b", False)):
        (tmp_path / name).mkdir()
        (tmp_path / name / "config.yaml").write_text(f"data:\n  normalize: {str(normalise).lower()}\n")
    units = rep.distance_units([Run({"finetune": tmp_path / "a", "train": tmp_path / "b"})])
    assert units == {"finetune": "waypoint spacings", "train": "m"}
