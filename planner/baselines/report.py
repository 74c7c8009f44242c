"""The baseline comparison as the paper prints it (Table I: SR / PT / PL per scenario and
planner), the per-instance CSV, and a PNG chart of SR and PT per scenario and planner.

``rows`` are ``planner.bench.summarize`` rows whose ``variant`` is a planner name.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from . import label
from .png import Canvas

# The paper's Table I (ilq_arm.tex), upper half: SR %, mean PT s and mean PL rad over successes.
# (RRT-Connect is not in the paper.)
PAPER_TABLE_I: dict[str, dict[str, dict[str, float]]] = {
    "ring2": {"ilq": {"SR": 96.8, "PT": 0.121, "PL": 10.109},
              "chomp": {"SR": 89.2, "PT": 5.777, "PL": 34.331},
              "br-chomp": {"SR": 44.0, "PT": 94.725, "PL": 34.362},
              "rrtstar": {"SR": 62.8, "PT": 15.110, "PL": 23.455}},
    "ring3": {"ilq": {"SR": 87.6, "PT": 0.866, "PL": 14.060},
              "chomp": {"SR": 80.4, "PT": 17.659, "PL": 31.899},
              "br-chomp": {"SR": 26.0, "PT": 130.511, "PL": 28.616},
              "rrtstar": {"SR": 56.8, "PT": 15.105, "PL": 16.794}},
    "ring4": {"ilq": {"SR": 86.0, "PT": 1.954, "PL": 15.767},
              "chomp": {"SR": 62.0, "PT": 44.726, "PL": 33.039},
              "br-chomp": {"SR": 42.4, "PT": 115.353, "PL": 32.445},
              "rrtstar": {"SR": 40.8, "PT": 15.101, "PL": 19.921}},
    "ring2_obs": {"ilq": {"SR": 95.2, "PT": 0.585, "PL": 7.893},
                  "chomp": {"SR": 98.8, "PT": 1.698, "PL": 12.78},
                  "br-chomp": {"SR": 73.6, "PT": 45.425, "PL": 10.541},
                  "rrtstar": {"SR": 87.6, "PT": 15.103, "PL": 8.665}},
}


def _fmt(v: Any, digits: int) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v:.{digits}f}" if isinstance(v, float) else str(v)


def _ordered(rows: Sequence[dict[str, Any]], key: str) -> list[str]:
    return list(dict.fromkeys(r[key] for r in rows))


def format_baseline_table(rows: Sequence[dict[str, Any]], paper: bool = True) -> str:
    """Markdown: one row per scenario, SR % / PT s / PL rad for every planner (paper Table I
    layout; PT and PL are means over successful instances). With ``paper``, the paper's numbers
    for the same scenarios and planners follow in a second table."""
    scenarios, planners = _ordered(rows, "scenario"), _ordered(rows, "variant")
    by = {(r["scenario"], r["variant"]): r for r in rows}
    head = ["scenario"] + [f"{label(p)} {m}" for p in planners for m in ("SR %", "PT (s)", "PL (rad)")]
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
    for s in scenarios:
        cells = [f"{s} (N={by[(s, planners[0])]['n']})" if (s, planners[0]) in by else s]
        for p in planners:
            r = by.get((s, p), {})
            cells += [_fmt(r.get("SR"), 1), _fmt(r.get("PT_mean"), 3), _fmt(r.get("PL"), 3)]
        lines.append("| " + " | ".join(cells) + " |")
    out = "\n".join(lines) + "\n"
    if paper:
        known = [s for s in scenarios if s in PAPER_TABLE_I]
        cols = [p for p in planners if any(p in PAPER_TABLE_I[s] for s in known)]
        if known and cols:
            head = ["paper Table I"] + [f"{label(p)} {m}" for p in cols for m in ("SR %", "PT (s)", "PL (rad)")]
            lines = ["", "| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
            for s in known:
                cells = [s]
                for p in cols:
                    t = PAPER_TABLE_I[s].get(p, {})
                    cells += [_fmt(t.get("SR"), 1), _fmt(t.get("PT"), 3), _fmt(t.get("PL"), 3)]
                lines.append("| " + " | ".join(cells) + " |")
            out += "\n".join(lines) + "\n"
    return out


def write_instances_csv(results: Iterable[Any], path: str | Path) -> None:
    """One line per (instance, planner): the ``InstanceResult`` fields."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    dicts = [r.to_dict() for r in results]
    keys = list(dicts[0].keys()) if dicts else ["scenario", "variant", "index"]
    with path.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=keys)
        writer.writeheader()
        for d in dicts:
            writer.writerow({k: ("" if v is None else v) for k, v in d.items()})


# -------------------------------------------------------------------------------------------
# the chart

COLORS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
          (140, 86, 75), (227, 119, 194), (127, 127, 127)]
GRID, AXIS, INK = (225, 225, 225), (60, 60, 60), (20, 20, 20)


def _panel(c: Canvas, box: tuple[int, int, int, int], scenarios: list[str], planners: list[str],
           values: dict[tuple[str, str], float], title: str, log: bool) -> None:
    x0, y0, x1, y1 = box
    c.text((x0 + x1) / 2, y0 - 34, title, INK, 2, "center")
    finite = [v for v in values.values() if v is not None and math.isfinite(v) and (v > 0 or not log)]
    if log:
        lo_e = math.floor(math.log10(min(finite))) if finite else -2
        hi_e = math.ceil(math.log10(max(finite))) if finite else 2
        if hi_e <= lo_e:
            hi_e = lo_e + 1
        ticks = [10.0 ** e for e in range(lo_e, hi_e + 1)]

        def ypos(v):
            return y1 - (math.log10(v) - lo_e) / (hi_e - lo_e) * (y1 - y0)
        bottom = y1
    else:
        ticks = [0, 20, 40, 60, 80, 100]

        def ypos(v):
            return y1 - v / 100.0 * (y1 - y0)
        bottom = y1
    for t in ticks:
        y = ypos(t)
        c.hline(x0, x1, y, GRID)
        lab = (f"{t:g}" if not log else (f"{t:g}" if t >= 0.01 else f"1E{int(math.log10(t))}"))
        c.text(x0 - 8, y - 7, lab, INK, 2, "right")
    c.frame(x0, y0, x1, y1, AXIS)
    groups = max(len(scenarios), 1)
    gw = (x1 - x0) / groups
    bw = gw * 0.8 / max(len(planners), 1)
    for g, s in enumerate(scenarios):
        gx = x0 + g * gw + gw * 0.1
        for k, p in enumerate(planners):
            v = values.get((s, p))
            bx = gx + k * bw
            if v is None or not math.isfinite(v) or (log and v <= 0):
                c.text(bx + bw / 2, bottom - 18, "X", COLORS[k % len(COLORS)], 2, "center")
                continue
            c.rect(bx + 1, ypos(v), bx + bw - 1, bottom, COLORS[k % len(COLORS)])
        c.text(x0 + g * gw + gw / 2, y1 + 10, s, INK, 2, "center")


def plot_sr_pt(rows: Sequence[dict[str, Any]], path: str | Path, title: str = "") -> None:
    """PNG: success rate (left) and mean planning time over successes, log scale (right),
    grouped by scenario, one colour per planner; X marks a planner with no success."""
    scenarios, planners = _ordered(rows, "scenario"), _ordered(rows, "variant")
    sr = {(r["scenario"], r["variant"]): r.get("SR") for r in rows}
    pt = {(r["scenario"], r["variant"]): r.get("PT_mean") for r in rows}
    plot_panels(path, scenarios, planners, [("SUCCESS RATE (%)", sr, False),
                                            ("PLANNING TIME (S, MEAN OVER SUCCESSES)", pt, True)], title)


def plot_panels(path: str | Path, groups: list[str], series: list[str],
                panels: Sequence[tuple[str, dict[tuple[str, str], float | None], bool]], title: str = "",
                names: dict[str, str] | None = None) -> None:
    """PNG: one bar chart per panel (its title, the values by (group, series), log scale or a
    0-100 % axis), side by side; bars grouped by ``groups``, one colour per series (legend:
    ``names``, else the planners' labels); X marks a missing value."""
    def name(s: str) -> str:
        return (names or {}).get(s) or label(s)

    panel_w = max(420, 70 * len(groups) * max(1, len(series)) // 2)
    k = len(panels)
    W = k * panel_w + 110 * (k - 1) + 150
    col_w = max([Canvas.text_width(name(p)) for p in series] + [100]) + 60
    per_row = max(1, int((W - 160) // col_w))
    legend_rows = math.ceil(len(series) / per_row)
    H = 500 + 30 * legend_rows
    c = Canvas(W, H)
    if title:
        c.text(W / 2, 14, title, INK, 2, "center")
    top, bottom = 110, 420
    for j, (heading, values, log) in enumerate(panels):
        x = 110 + j * (panel_w + 110)
        _panel(c, (x, top, x + panel_w, bottom), groups, series, values, heading, log)
    lx, ly = 110, 470
    for k, p in enumerate(series):
        x = lx + (k % per_row) * col_w
        y = ly + (k // per_row) * 30
        c.rect(x, y, x + 18, y + 14, COLORS[k % len(COLORS)])
        c.text(x + 26, y, name(p), INK, 2)
    c.save(path)
