"""The per-sensor table of ``experiments.evaluate_sensors``: the registration figures of each
(sensor, scene) cell of a sensor test set side by side, the cells of a sensor pooled, and the
mean over cells; optionally another output root's ``ours`` beside this one's, with a verdict.

Pure functions of the ``results.json`` dicts ``experiments.evaluate`` writes
(:func:`featnet_jax.evaluation.report.write_registration_report`: ``{method: figures}``, NaN
stored as ``null``); nothing here reads files or runs the network.

Figures per method, the keys of ``results.json`` (:data:`TABLE_KEYS`): ``success_rate`` (0..1),
``avg_iterations`` (RANSAC iterations, mean over pairs) and ``precision_1m`` (0..1). Pooling the
cells of a sensor weights each cell by its ``num_pairs`` (pairs x trials), so a pooled success
rate is the successes over the pairs; precision @1 m is pooled over keypoints within a cell
(``metrics.aggregate_registration``) and weighted by pairs across cells (``results.json`` keeps
no keypoint counts). A cell without a figure (``null``) is left out of that figure's average.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any, Mapping, Sequence

#: The figures of a method in the table: keys of ``results.json``.
TABLE_KEYS = ("success_rate", "avg_iterations", "precision_1m")
#: Column headings of :data:`TABLE_KEYS` in the Markdown table, and whether a figure is a share
#: (printed in %).
KEY_HEADINGS = {"success_rate": ("success %", True), "avg_iterations": ("iter", False),
                "precision_1m": ("prec@1m %", True)}
#: The method two output roots are compared by (``--compare``): the network.
COMPARED_METHOD = "ours"
#: What decides a verdict, in order: a higher success rate, then a higher precision @1 m.
VERDICT_KEYS = ("success_rate", "precision_1m")
#: Settings of an evaluation that say nothing about its results (``settings.json``).
VOLATILE_SETTINGS = ("wall_s", "rre_definition")

_MISSING = object()

Figures = Mapping[str, Any]          # one method's figures: TABLE_KEYS + num_pairs
Results = Mapping[str, Figures]      # results.json: {method: figures}


@dataclasses.dataclass(frozen=True)
class CellResults:
    """The ``results.json`` of one cell (``OUT/<sensor>/<scene>/``); ``results`` None when the
    cell has none (a compared root that lacks it)."""
    sensor: str
    scene: str
    results: Results | None


def _value(x: Any) -> float | None:
    """A figure as a float, None for a missing one (``null`` / NaN)."""
    if x is None:
        return None
    x = float(x)
    return None if math.isnan(x) else x


def method_figures(results: Results | None, method: str) -> dict[str, Any] | None:
    """``num_pairs`` and :data:`TABLE_KEYS` of ``method`` in ``results`` (None when absent)."""
    if results is None or method not in results:
        return None
    r = results[method]
    return {"num_pairs": int(r.get("num_pairs") or 0),
            **{k: _value(r.get(k)) for k in TABLE_KEYS}}


def _combined(figures: Sequence[Figures | None], by_pairs: bool) -> dict[str, Any] | None:
    """Each key of :data:`TABLE_KEYS` averaged over the cells with a value, each cell weighted
    by its ``num_pairs`` (``by_pairs``) or equally; ``num_pairs`` summed, ``cells`` counted.
    None when no cell has figures."""
    figures = [f for f in figures if f is not None]
    if not figures:
        return None
    out: dict[str, Any] = {"cells": len(figures),
                           "num_pairs": sum(int(f["num_pairs"]) for f in figures)}
    for k in TABLE_KEYS:
        have = [(int(f["num_pairs"]) if by_pairs else 1, f[k]) for f in figures
                if _value(f.get(k)) is not None]
        weight = sum(n for n, _ in have)
        out[k] = sum(n * x for n, x in have) / weight if weight else None
    return out


def pooled_figures(figures: Sequence[Figures | None]) -> dict[str, Any] | None:
    """Figures of several cells of one method pooled, each cell weighted by its ``num_pairs``:
    ``sum_c n_c x_c / sum_c n_c`` over the cells with a value of ``x``; ``num_pairs`` summed,
    ``cells`` counted. None when no cell has figures."""
    return _combined(figures, by_pairs=True)


def mean_figures(figures: Sequence[Figures | None]) -> dict[str, Any] | None:
    """Figures of several cells of one method averaged with equal weights (the mean over
    cells), each over the cells with a value; ``num_pairs`` summed, ``cells`` counted."""
    return _combined(figures, by_pairs=False)


def verdict(mine: Figures | None, other: Figures | None) -> dict[str, Any] | None:
    """Whether ``mine`` is better than ``other`` (one method's figures each): the first key of
    :data:`VERDICT_KEYS` on which they differ decides, higher is better.

    Returns ``{"verdict": "better" | "worse" | "same", "key": deciding key or None,
    "difference": mine - other of that key or 0.0}``; None when either side has no figures.
    """
    if mine is None or other is None:
        return None
    for k in VERDICT_KEYS:
        a, b = _value(mine.get(k)), _value(other.get(k))
        if a is None or b is None or math.isclose(a, b, rel_tol=0.0, abs_tol=1e-12):
            continue
        return {"verdict": "better" if a > b else "worse", "key": k, "difference": a - b}
    return {"verdict": "same", "key": None, "difference": 0.0}


def _comparison(mine: Sequence[CellResults], other: Mapping[tuple[str, str], CellResults],
                combine) -> dict[str, Any]:
    """``combine`` of :data:`COMPARED_METHOD` over the cells of ``mine`` that ``other`` has too,
    on both sides, and the verdict of the two."""
    both = [c for c in mine if method_figures(other[(c.sensor, c.scene)].results,
                                              COMPARED_METHOD) is not None]
    a = combine([method_figures(c.results, COMPARED_METHOD) for c in both])
    b = combine([method_figures(other[(c.sensor, c.scene)].results, COMPARED_METHOD)
                 for c in both])
    return {"cells": len(both), "mine": a, "other": b, "verdict": verdict(a, b)}


def sensor_table(cells: Sequence[CellResults], methods: Sequence[str],
                 compare: Sequence[CellResults] | None = None) -> dict[str, Any]:
    """The table of the cells of an output root.

    Args:
      cells: the cells in table order (the sensor test matrix's), each with its results.
      methods: the methods of the columns (keys of the results).
      compare: the same cells (same sensor and scene) of another output root, or None; their
        :data:`COMPARED_METHOD` figures are set beside this root's.
    Returns:
      A JSON-ready dict: ``methods``; ``cells``: per cell ``sensor``, ``scene``, ``num_pairs``,
      ``methods`` ``{method: figures | None}``; ``sensors``: per sensor (in order of first
      appearance) ``sensor``, ``cells`` (its count), ``num_pairs``, ``methods`` pooled by
      :func:`pooled_figures`; ``mean``: ``cells``, ``num_pairs``, ``methods`` averaged by
      :func:`mean_figures`. With ``compare``, every row also has ``compare``: ``{"cells"
      (count compared), "mine", "other" (figures of the compared method over those cells),
      "verdict"}`` (:func:`verdict`); a pooled row compares only the cells both roots have.
    """
    cells = list(cells)
    by_cell = None
    if compare is not None:
        by_cell = {(c.sensor, c.scene): c for c in compare}
        missing = [f"{c.sensor}/{c.scene}" for c in cells if (c.sensor, c.scene) not in by_cell]
        if missing:
            raise ValueError(f"compare lacks the cells {', '.join(missing)}")

    def row(group: Sequence[CellResults], combine) -> dict[str, Any]:
        figs = {m: combine([method_figures(c.results, m) for c in group]) for m in methods}
        pairs = next((f["num_pairs"] for f in figs.values() if f is not None), 0)
        out: dict[str, Any] = {"num_pairs": pairs, "methods": figs}
        if by_cell is not None:
            out["compare"] = _comparison(group, by_cell, combine)
        return out

    def one(figures: Sequence[Figures | None]) -> Figures | None:
        return figures[0] if figures else None

    table: dict[str, Any] = {"methods": list(methods), "keys": list(TABLE_KEYS),
                             "cells": [], "sensors": []}
    for c in cells:
        table["cells"].append({"sensor": c.sensor, "scene": c.scene, **row([c], one)})
    for sensor in dict.fromkeys(c.sensor for c in cells):
        group = [c for c in cells if c.sensor == sensor]
        table["sensors"].append({"sensor": sensor, "cells": len(group),
                                 **row(group, pooled_figures)})
    table["mean"] = {"cells": len(cells), **row(cells, mean_figures)}
    return table


def _fmt(x: float | None, share: bool) -> str:
    if x is None:
        return "n/a"
    return f"{100 * x:.1f}" if share else f"{x:.0f}"


def _figure_cells(figures: Figures | None) -> list[str]:
    return [_fmt(None if figures is None else figures.get(k), KEY_HEADINGS[k][1])
            for k in TABLE_KEYS]


def _verdict_text(comparison: Mapping[str, Any], cells: int) -> str:
    v = comparison["verdict"]
    if v is None:
        return "n/a"
    text = v["verdict"]
    if v["key"] is not None:
        text += f" ({100 * v['difference']:+.1f} pp {KEY_HEADINGS[v['key']][0].split()[0]})"
    if comparison["cells"] < cells:
        text += f" ({comparison['cells']} of {cells} cells)"
    return text


def table_markdown(table: Mapping[str, Any], title: str, compare_label: str | None = None,
                   notes: Sequence[str] = ()) -> str:
    """:func:`sensor_table`'s ``table`` as Markdown: a table per cell, one per sensor (pooled),
    the mean over cells. ``compare_label`` names the compared root in the headings (required
    when the table has comparisons); ``notes`` are lines added under the tables."""
    methods = table["methods"]
    has_compare = "compare" in table["mean"]
    heads = [f"{m} {KEY_HEADINGS[k][0]}" for m in methods for k in TABLE_KEYS]
    if has_compare:
        heads += [f"{compare_label} {COMPARED_METHOD} {KEY_HEADINGS[k][0]}" for k in TABLE_KEYS]
        heads.append(f"{COMPARED_METHOD} vs {compare_label}")

    def body(r: Mapping[str, Any], cells: int) -> list[str]:
        out = [f for m in methods for f in _figure_cells(r["methods"][m])]
        if has_compare:
            out += _figure_cells(r["compare"]["other"]) + [_verdict_text(r["compare"], cells)]
        return out

    def block(heading: str, first: list[str], rows: list[tuple[list[str], Mapping, int]]
              ) -> list[str]:
        cols = first + ["pairs"] + heads
        lines = [f"## {heading}", "", "| " + " | ".join(cols) + " |",
                 "|" + "---|" * len(cols)]
        lines += ["| " + " | ".join(lead + [str(r["num_pairs"])] + body(r, n)) + " |"
                  for lead, r, n in rows]
        return lines + [""]

    lines = [f"# {title}", ""]
    lines += block("Per cell", ["sensor", "scene"],
                   [([c["sensor"], c["scene"]], c, 1) for c in table["cells"]])
    lines += block("Per sensor (its cells pooled, weighted by pairs)", ["sensor", "cells"],
                   [([s["sensor"], str(s["cells"])], s, s["cells"]) for s in table["sensors"]])
    mean = table["mean"]
    lines += block("Mean over cells (equal weights)", ["cells"],
                   [([str(mean["cells"])], mean, mean["cells"])])
    lines += [f"success: RTE < 2 m and RRE < 5 deg; iter: RANSAC iterations, mean over pairs; "
              "prec@1m: share of keypoint matches within 1 m (paper Fig. 4). Pooled rows weight "
              "each cell by its pairs; n/a: no figure."]
    if has_compare:
        lines += [f"{COMPARED_METHOD} vs {compare_label}: better / worse by the success rate, "
                  "ties by prec@1m (pp: percentage points); pooled rows over the cells both "
                  "have."]
    for note in notes:
        lines += ["", note]
    return "\n".join(lines + [""])


def settings_differences(old: Mapping[str, Any], new: Mapping[str, Any]) -> list[str]:
    """The keys of ``new`` whose value in ``old`` (a cell's ``settings.json``) differs, as
    ``"key: old -> new"`` (keys of :data:`VOLATILE_SETTINGS` ignored; a key ``old`` lacks
    differs). Empty: the cell's results are those of ``new``."""
    return [f"{k}: {old.get(k, '(none)')!r} -> {v!r}" for k, v in new.items()
            if k not in VOLATILE_SETTINGS and old.get(k, _MISSING) != v]

