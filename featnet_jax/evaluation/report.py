"""The report files of ``experiments.evaluate``: JSON results, a Markdown table, the figure.

* registration (paper Table 2, Fig. 4): ``results.json``, ``settings.json``, ``results.md``,
  ``precision.png`` (:func:`write_registration_report`);
* descriptor matching (Table 1): ``descriptors.json``, ``descriptors.md``, ``roc.png``
  (:func:`write_descriptor_report`).
"""
from __future__ import annotations

import json
import os
from typing import Any, Mapping

from featnet_jax import acceptance
from featnet_jax.evaluation import metrics, plots
from featnet_jax.evaluation.baselines import METHOD_NAMES
from featnet_jax.evaluation.cluster_validation import TABLE1_RADIUS

#: Display names of the descriptors of the Table 1 task.
DESCRIPTOR_NAMES = {"ours": "3DFeat-Net (ours)", "fpfh": "FPFH"}


def _write_json(path: str, obj: Any) -> None:
    with open(path, "w") as fh:
        json.dump(metrics.json_safe(obj), fh, indent=2)


def write_descriptor_report(out_dir: str | os.PathLike, results: Mapping[str, Mapping[str, Any]],
                            weights: str | None, dataset: str, data_dir: str) -> str:
    """Write ``descriptors.json``, ``descriptors.md`` and ``roc.png`` into ``out_dir``.

    Args:
      results: :func:`featnet_jax.evaluation.protocol.evaluate_descriptors`'s output.
      weights: description of the network weights (None: not used). dataset, data_dir: what was
        evaluated (recorded in the JSON file).
    Returns:
      The Markdown text written to ``descriptors.md``.
    """
    out = lambda name: os.path.join(os.fspath(out_dir), name)  # noqa: E731
    summary = {m: {k: r[k] for k in ("fpr95", "num_pairs", "num_matching")}
               for m, r in results.items()}
    _write_json(out("descriptors.json"),
                {**summary, "_settings": {"weights": weights, "radius_m": TABLE1_RADIUS,
                                          "dataset": dataset, "data_dir": data_dir}})
    lines = ["# Descriptor matching (paper Table 1)", "",
             "| Descriptor | FPR @ 95 % recall | Pairs (matching) |", "|---|---|---|"]
    lines += [f"| {DESCRIPTOR_NAMES[m]} | {100 * r['fpr95']:.2f} % | {r['num_pairs']} "
              f"({r['num_matching']}) |" for m, r in summary.items()]
    lines += ["", f"Cluster radius r = {TABLE1_RADIUS:g} m for both; descriptors at the "
              "cluster centre; Euclidean distances.", ""]
    md = "\n".join(lines)
    with open(out("descriptors.md"), "w") as fh:
        fh.write(md)
    plots.plot_roc({DESCRIPTOR_NAMES[m]: metrics.roc_curve(r["distances"], r["labels"])
                    for m, r in results.items()}, out("roc.png"),
                   {DESCRIPTOR_NAMES[m]: r["fpr95"] for m, r in results.items()})
    return md


def registration_settings(dataset: str, data_dir: str, methods, weights: str | None,
                          eval_settings, max_pairs: int | None, config, ransac) -> dict[str, Any]:
    """What a registration evaluation ran, as ``settings.json`` records it (``experiments.evaluate``
    and ``experiments.evaluate_sensors`` write the same keys, so each reads the other's folders):
    ``eval_settings`` a ``protocol.EvalSettings``, ``config`` the ``FeatNetConfig`` used,
    ``ransac`` the ``RansacConfig``; ``trust_rules_sha256`` names the trust rules that judged
    the ``trusted`` column (:func:`featnet_jax.acceptance.rules_digest`)."""
    return {"dataset": dataset, "data_dir": data_dir, "methods": list(methods),
            "weights": weights, "trials": eval_settings.trials, "seed": eval_settings.seed,
            "max_pairs": max_pairs, "num_points": eval_settings.num_points,
            "rotate": eval_settings.rotate, "match_direction": eval_settings.match_direction,
            "nms_radius": config.nms_radius, "beta": config.beta,
            "matmul_dtype": config.matmul_dtype, "detector_nsample": config.detector_nsample,
            "detector_stride": config.detector_stride, "max_keypoints": config.max_keypoints,
            "ransac_threshold": ransac.threshold, "ransac_max_iterations": ransac.max_iterations,
            "trust_rules_sha256": acceptance.rules_digest()}


def write_registration_report(out_dir: str | os.PathLike,
                              results: Mapping[str, Mapping[str, Any]],
                              settings: Mapping[str, Any]) -> str:
    """Write ``results.json``, ``settings.json``, ``results.md`` and ``precision.png``.

    Args:
      results: :func:`featnet_jax.evaluation.protocol.evaluate_registration`'s output.
      settings: what was run, written to ``settings.json`` as given (plus ``rre_definition``);
        the Markdown names ``dataset``, ``trials``, ``weights``, ``seed``, ``rotate``,
        ``num_points``, ``max_keypoints``, ``nms_radius``, ``beta``, ``ransac_threshold``,
        ``ransac_max_iterations`` and ``match_direction`` from it.
    Returns:
      The Markdown text written to ``results.md``.
    """
    out = lambda name: os.path.join(os.fspath(out_dir), name)  # noqa: E731
    s = settings
    _write_json(out("results.json"), results)
    _write_json(out("settings.json"), {**s, "rre_definition": metrics.RRE_DEFINITION})
    first = next(iter(results.values()))
    trials = s["trials"]
    title = (f"Registration on {s['dataset']} ({first['num_pairs'] // trials} pairs"
             + (f" x {trials} random-yaw trials" if trials > 1 else "") + ")")
    md = metrics.results_markdown(results, title, METHOD_NAMES)
    md += (f"\nWeights: {s['weights'] or 'not used'}. Seed {s['seed']}; clouds randomly rotated "
           f"about z: {s['rotate']}, downsampled to {s['num_points']} points; M = "
           f"{s['max_keypoints']}, r_nms = {s['nms_radius']} m, beta = {s['beta']}; "
           f"RANSAC threshold {s['ransac_threshold']} m, cap {s['ransac_max_iterations']}; "
           f"matching direction {s['match_direction']}.\n")
    with open(out("results.md"), "w") as fh:
        fh.write(md)
    plots.plot_precision_curves(first["thresholds"], {METHOD_NAMES[m]: r["precision_curve"]
                                                      for m, r in results.items()},
                                out("precision.png"),
                                title=f"Keypoint match precision ({s['dataset']})")
    return md
