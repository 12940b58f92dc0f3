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

Every success rate carries its Wilson 95 % interval (``success_ci``,
:func:`featnet_jax.evaluation.intervals.wilson_interval`) over its pairs; the mean over cells
(an average of rates) has none. With a compared root, the rows also hold paired tests of the two
``ours`` on the same pairs, matched by (cell, pair, trial) from each cell's ``pairs.csv`` rows
(:attr:`CellResults.pairs`): McNemar's exact test on success and a paired bootstrap of the
difference of pooled precision @1 m (``correct_1m`` / ``n_overlap``); a pooled row pools the
matched pairs of its cells. ``ours`` is also set against each other method of the same root
(ISS + FPFH): McNemar on the same pairs and the ratio of the two precisions @1 m.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any, Mapping, Sequence

import numpy as np

from featnet_jax.evaluation import intervals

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
#: Columns of a ``pairs.csv`` row the paired tests read (``protocol.PAIR_FIELDS``).
PAIR_KEYS = ("method", "pair", "trial", "success", "correct_1m", "n_overlap")
#: Bootstrap resamples of the paired precision difference.
N_BOOT = 2000
#: Settings of an evaluation that say nothing about its results (``settings.json``).
VOLATILE_SETTINGS = ("wall_s", "rre_definition")

_MISSING = object()

Figures = Mapping[str, Any]          # one method's figures: TABLE_KEYS + num_pairs
Results = Mapping[str, Figures]      # results.json: {method: figures}


@dataclasses.dataclass(frozen=True)
class CellResults:
    """The ``results.json`` of one cell (``OUT/<sensor>/<scene>/``); ``results`` None when the
    cell has none (a compared root that lacks it). ``pairs``: the rows of the cell's
    ``pairs.csv`` (``protocol.PAIR_FIELDS``, values as read: strings or numbers), None without
    one (no paired tests for the cell)."""
    sensor: str
    scene: str
    results: Results | None
    pairs: Sequence[Mapping[str, Any]] | None = None


def _value(x: Any) -> float | None:
    """A figure as a float, None for a missing one (``null`` / NaN)."""
    if x is None:
        return None
    x = float(x)
    return None if math.isnan(x) else x


def _success_ci(successes: int, n: int) -> list[float] | None:
    """The Wilson 95 % interval ``[lo, hi]`` of ``successes`` of ``n`` (None at n = 0)."""
    return list(intervals.wilson_interval(successes, n)) if n > 0 else None


def method_figures(results: Results | None, method: str) -> dict[str, Any] | None:
    """``num_pairs``, :data:`TABLE_KEYS`, ``num_success`` and ``success_ci`` (the Wilson 95 %
    interval ``[lo, hi]`` of the success rate, None without one) of ``method`` in ``results``
    (None when absent). ``num_success`` is ``results.json``'s, else the rate times the pairs."""
    if results is None or method not in results:
        return None
    r = results[method]
    n = int(r.get("num_pairs") or 0)
    out: dict[str, Any] = {"num_pairs": n, **{k: _value(r.get(k)) for k in TABLE_KEYS}}
    rate = out["success_rate"]
    if rate is None or n == 0:
        out.update(num_success=None, success_ci=None)
    else:
        k = r.get("num_success")
        k = int(k) if k is not None else int(round(rate * n))
        out.update(num_success=k, success_ci=_success_ci(k, n))
    return out


def _combined(figures: Sequence[Figures | None], by_pairs: bool) -> dict[str, Any] | None:
    """Each key of :data:`TABLE_KEYS` averaged over the cells with a value, each cell weighted
    by its ``num_pairs`` (``by_pairs``) or equally; ``num_pairs`` summed, ``cells`` counted;
    ``num_success`` summed over the cells with a success rate, and ``success_ci`` its Wilson
    interval over their pairs when ``by_pairs`` (None for equal weights). None when no cell has
    figures."""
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
    counted = [f for f in figures if f.get("num_success") is not None]
    out["num_success"] = sum(int(f["num_success"]) for f in counted) if counted else None
    out["success_ci"] = (_success_ci(out["num_success"],
                                     sum(int(f["num_pairs"]) for f in counted))
                         if by_pairs and counted else None)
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


def _truth(x: Any) -> bool:
    if isinstance(x, str):
        if x.strip().lower() not in ("true", "false", "1", "0"):
            raise ValueError(f"pairs.csv: success {x!r} is not True / False")
        return x.strip().lower() in ("true", "1")
    return bool(x)


def pair_records(rows: Sequence[Mapping[str, Any]] | None, method: str
                 ) -> dict[tuple[int, int], tuple[bool, int, int]] | None:
    """The per-pair records of ``method`` in a cell's ``pairs.csv`` rows, keyed by ``(pair,
    trial)``: ``(success, correct_1m, n_overlap)``. None without rows or when they lack a column
    of :data:`PAIR_KEYS` (a ``pairs.csv`` of an older layout); ``ValueError`` for a value that
    does not parse."""
    if rows is None:
        return None
    out: dict[tuple[int, int], tuple[bool, int, int]] = {}
    for r in rows:
        if any(r.get(k) in (None, "") for k in PAIR_KEYS):
            return None
        if r["method"] != method:
            continue
        out[(int(r["pair"]), int(r["trial"]))] = (
            _truth(r["success"]), int(float(r["correct_1m"])), int(float(r["n_overlap"])))
    return out


def paired_tests(pairs: Sequence[tuple[Mapping, Mapping]], seed: int = 0,
                 n_boot: int = N_BOOT) -> dict[str, Any] | None:
    """McNemar and the paired precision bootstrap of A against B over the pairs both have.

    Args:
      pairs: per cell, ``(A's records, B's records)`` of :func:`pair_records` (the cells
        without records on both sides left out by the caller); pairs are matched by (cell,
        pair, trial).
      seed: seed of the bootstrap's generator. n_boot: its resamples.
    Returns:
      None without a matched pair, else ``{"pairs": matched, "cells": cells with one,
      "mcnemar": {"b_only", "a_only", "p_value"}, "precision": {"difference", "lo", "hi",
      "p"}}`` (A - B on a 0..1 scale, a 95 % percentile interval; None where undefined).
    """
    a, b, cells = [], [], 0
    for ra, rb in pairs:
        keys = sorted(set(ra) & set(rb))
        cells += bool(keys)
        a += [ra[k] for k in keys]
        b += [rb[k] for k in keys]
    if not a:
        return None
    xa, xb = np.asarray(a, np.int64), np.asarray(b, np.int64)
    m = intervals.mcnemar(xa[:, 0].astype(bool), xb[:, 0].astype(bool))
    diff, lo, hi, p = intervals.paired_bootstrap_precision(
        xa[:, 1], xa[:, 2], xb[:, 1], xb[:, 2], np.random.default_rng(seed), n_boot)
    return {"pairs": len(a), "cells": cells,
            "mcnemar": {"b_only": m.b_only, "a_only": m.a_only, "p_value": m.p_value},
            "precision": {k: _value(v) for k, v in
                          (("difference", diff), ("lo", lo), ("hi", hi), ("p", p))}}


def paired_rows(rows_a: Sequence[Mapping[str, Any]], rows_b: Sequence[Mapping[str, Any]],
                method: str = COMPARED_METHOD, seed: int = 0) -> dict[str, Any] | None:
    """Two runs of one pair set (``pairs.csv`` rows of each, e.g. two ``experiments.evaluate``
    runs of the real example pair's 30 trials) compared on ``method``: :func:`paired_tests` of
    A against B over the (pair, trial) both have; None when either has no record of it."""
    a, b = pair_records(rows_a, method), pair_records(rows_b, method)
    if not a or not b:
        return None
    return paired_tests([(a, b)], seed)


def _comparison(mine: Sequence[CellResults], other: Mapping[tuple[str, str], CellResults],
                combine, seed: int) -> dict[str, Any]:
    """``combine`` of :data:`COMPARED_METHOD` over the cells of ``mine`` that ``other`` has too,
    on both sides, the verdict of the two and their :func:`paired_tests` (``paired``)."""
    both = [c for c in mine if method_figures(other[(c.sensor, c.scene)].results,
                                              COMPARED_METHOD) is not None]
    a = combine([method_figures(c.results, COMPARED_METHOD) for c in both])
    b = combine([method_figures(other[(c.sensor, c.scene)].results, COMPARED_METHOD)
                 for c in both])
    records = [(pair_records(c.pairs, COMPARED_METHOD),
                pair_records(other[(c.sensor, c.scene)].pairs, COMPARED_METHOD)) for c in both]
    paired = paired_tests([r for r in records if r[0] is not None and r[1] is not None], seed)
    return {"cells": len(both), "mine": a, "other": b, "verdict": verdict(a, b),
            "paired": paired}


def _against(group: Sequence[CellResults], figs: Mapping[str, Figures | None], method: str,
             seed: int) -> dict[str, Any]:
    """:data:`COMPARED_METHOD` against ``method`` of the same root over ``group``: the ratio
    of their precision @1 m (the row's figures; None where either is missing or ``method``'s
    is 0) and :func:`paired_tests` of the two on the same pairs (``paired``)."""
    a, b = figs.get(COMPARED_METHOD), figs.get(method)
    pa = None if a is None else _value(a.get("precision_1m"))
    pb = None if b is None else _value(b.get("precision_1m"))
    ratio = pa / pb if pa is not None and pb else None
    records = [(pair_records(c.pairs, COMPARED_METHOD), pair_records(c.pairs, method))
               for c in group]
    paired = paired_tests([r for r in records if r[0] and r[1]], seed)
    return {"precision_ratio": ratio, "paired": paired}


def sensor_table(cells: Sequence[CellResults], methods: Sequence[str],
                 compare: Sequence[CellResults] | None = None, seed: int = 0) -> dict[str, Any]:
    """The table of the cells of an output root.

    Args:
      cells: the cells in table order (the sensor test matrix's), each with its results.
      methods: the methods of the columns (keys of the results).
      compare: the same cells (same sensor and scene) of another output root, or None; their
        :data:`COMPARED_METHOD` figures are set beside this root's.
      seed: seed of each row's paired bootstrap (the same for every row).
    Returns:
      A JSON-ready dict: ``methods``; ``cells``: per cell ``sensor``, ``scene``, ``num_pairs``,
      ``methods`` ``{method: figures | None}``; ``sensors``: per sensor (in order of first
      appearance) ``sensor``, ``cells`` (its count), ``num_pairs``, ``methods`` pooled by
      :func:`pooled_figures`; ``mean``: ``cells``, ``num_pairs``, ``methods`` averaged by
      :func:`mean_figures`. With ``compare``, every row also has ``compare``: ``{"cells"
      (count compared), "mine", "other" (figures of the compared method over those cells),
      "verdict", "paired"}`` (:func:`verdict`, :func:`paired_tests` of this root's against the
      other's, None without per-pair records); a pooled row compares only the cells both roots
      have. Figures carry ``num_success`` and ``success_ci`` (:func:`method_figures`). With
      :data:`COMPARED_METHOD` and other methods in ``methods``, every row also has
      ``against``: ``{method: {"precision_ratio", "paired"}}`` (:func:`_against`: ours on the
      same pairs as each other method of this root).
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
        if COMPARED_METHOD in methods and len(methods) > 1:
            out["against"] = {m: _against(group, figs, m, seed) for m in methods
                              if m != COMPARED_METHOD}
        if by_cell is not None:
            out["compare"] = _comparison(group, by_cell, combine, seed)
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


def _success_text(figures: Figures | None) -> str:
    """``85.0 % [73-92]``: the success rate and its Wilson 95 % interval (when it has one)."""
    x = None if figures is None else figures.get("success_rate")
    ci = None if figures is None else figures.get("success_ci")
    if x is None or ci is None:
        return _fmt(x, True)
    return f"{100 * x:.1f} % [{100 * ci[0]:.0f}-{100 * ci[1]:.0f}]"


def _figure_cells(figures: Figures | None) -> list[str]:
    return [_success_text(figures) if k == "success_rate" else
            _fmt(None if figures is None else figures.get(k), KEY_HEADINGS[k][1])
            for k in TABLE_KEYS]


def _pp(x: float) -> str:
    return f"{100 * x:+.1f}"


def _paired_cells(comparison: Mapping[str, Any]) -> list[str]:
    """McNemar's p with the discordant counts, the precision difference with its interval."""
    p = comparison.get("paired")
    if p is None:
        return ["n/a", "n/a"]
    m, d = p["mcnemar"], p["precision"]
    mc = f"{m['p_value']:.3f} ({m['a_only']} vs {m['b_only']})"
    if d["difference"] is None:
        return [mc, "n/a"]
    prec = _pp(d["difference"])
    if d["lo"] is not None:
        prec += f" [{_pp(d['lo'])}, {_pp(d['hi'])}] p {d['p']:.3f}"
    return [mc, prec]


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
    others = list(table["mean"].get("against", {}))
    for m in others:
        heads += [f"{COMPARED_METHOD} vs {m}: McNemar p ({COMPARED_METHOD} only vs {m} only)",
                  f"prec@1m {COMPARED_METHOD} / {m}"]
    if has_compare:
        heads += [f"{compare_label} {COMPARED_METHOD} {KEY_HEADINGS[k][0]}" for k in TABLE_KEYS]
        heads.append(f"{COMPARED_METHOD} vs {compare_label}")
        heads += [f"McNemar p ({COMPARED_METHOD} only vs {compare_label} only)",
                  f"prec@1m {COMPARED_METHOD} - {compare_label} pp [95 %]"]

    def body(r: Mapping[str, Any], cells: int) -> list[str]:
        out = [f for m in methods for f in _figure_cells(r["methods"][m])]
        for m in others:
            against = r["against"][m]
            ratio = against["precision_ratio"]
            out += [_paired_cells(against)[0], "n/a" if ratio is None else f"{ratio:.2f}x"]
        if has_compare:
            out += (_figure_cells(r["compare"]["other"]) + [_verdict_text(r["compare"], cells)]
                    + _paired_cells(r["compare"]))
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
    lines += [f"success: RTE < 2 m and RRE < 5 deg, in brackets its Wilson 95 % interval over "
              "the row's pairs (none for the mean over cells); iter: RANSAC iterations, mean "
              "over pairs; prec@1m: share of keypoint matches within 1 m (paper Fig. 4). Pooled "
              "rows weight each cell by its pairs; n/a: no figure."]
    if others:
        lines += [f"{COMPARED_METHOD} vs another method of this root, on the same pairs: "
                  "McNemar's exact p on success, with the pairs only one of the two "
                  "registered; prec@1m ratio: the row's two precisions @1 m divided."]
    if has_compare:
        lines += [f"{COMPARED_METHOD} vs {compare_label}: better / worse by the success rate, "
                  "ties by prec@1m (pp: percentage points); pooled rows over the cells both "
                  "have. Paired on the same pairs (matched by cell, pair and trial from each "
                  "cell's pairs.csv; a row pools the matched pairs of its cells): McNemar's "
                  "exact p on success, with the pairs only ours registered vs only "
                  f"{compare_label}'s; prec@1m ours - {compare_label}: the difference of pooled "
                  "precision "
                  f"@1 m in pp with a paired-bootstrap ({N_BOOT} resamples of pairs) 95 % "
                  "interval and p; n/a: no per-pair records on both sides."]
    for note in notes:
        lines += ["", note]
    return "\n".join(lines + [""])


def settings_differences(old: Mapping[str, Any], new: Mapping[str, Any]) -> list[str]:
    """The keys of ``new`` whose value in ``old`` (a cell's ``settings.json``) differs, as
    ``"key: old -> new"`` (keys of :data:`VOLATILE_SETTINGS` ignored; a key ``old`` lacks
    differs). Empty: the cell's results are those of ``new``."""
    return [f"{k}: {old.get(k, '(none)')!r} -> {v!r}" for k, v in new.items()
            if k not in VOLATILE_SETTINGS and old.get(k, _MISSING) != v]

