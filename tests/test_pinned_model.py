"""The shipped model, pinned: the real Oxford example pair through the evaluation protocol.

Three seeded trials (``EvalSettings(trials=3, seed=0)``: each cloud randomly rotated about z and
downsampled to 16,384 points, M = 1,024 keypoints, RANSAC 1.0 m / 99 % / cap 10,000, matching in
the original's direction ``1to2``) with the weights in ``featnet_jax/weights``.

Measured when the default took the 4 m cluster ball (the shipped ``default`` weights,
2026-12-25, 2-vCPU AMD EPYC; BUILD_NOTES.md section 9): precision at 1 m 23.43 % (510 of 2,177
overlapping keypoints of cloud 1; per trial 23.7 %, 20.4 %, 26.2 %), success 3 of 3 (RTE
0.08-0.14 m, RRE 0.2-0.6 deg), 1,229 RANSAC iterations on average (at the 2 m ball: 16.92 %,
3,200). The test fails when

* precision at 1 m < 23.43 % - 3.0 points (``PRECISION_MARGIN``): 3 points absorb numerical
  differences between CPUs and library versions, while the same weights at the paper's 2 m
  ball give ~17 % and random weights a few per cent;
* success < 3 of 3 (margin 0 trials): every trial succeeds with an RTE ~20x inside the 2 m bound.

Re-measure (and update the figures here) when the shipped weights change on purpose:
``python -m experiments.evaluate --dataset=example --data_dir=../shared/data/3dfeatnet_example
--output_dir=OUT --trials=3 --methods=ours``. About 30 s on that CPU.
"""
from __future__ import annotations

import pytest

from _cli import EXAMPLE
from featnet_jax import pretrained
from featnet_jax.config import RansacConfig
from featnet_jax.datasets import get_dataset
from featnet_jax.evaluation.protocol import EvalSettings, evaluate_registration

TRIALS = 3
#: Pooled precision at 1 m of the three trials, measured (see the module docstring).
MEASURED_PRECISION_1M = 0.2343
#: Allowed drop of the precision at 1 m, absolute (3 percentage points).
PRECISION_MARGIN = 0.03
#: Successful trials required (all of them: margin 0).
MIN_SUCCESSES = TRIALS


def test_shipped_weights_on_the_example_pair():
    if not (EXAMPLE / "oxford_270.bin").is_file():
        pytest.skip(f"{EXAMPLE} not present (the real Oxford example pair, ../shared)")
    variables, config = pretrained.load_default()
    res = evaluate_registration(get_dataset("example", EXAMPLE), ["ours"], variables, config,
                                RansacConfig(), EvalSettings(trials=TRIALS, seed=0),
                                progress=False)["ours"]
    assert res["num_pairs"] == TRIALS
    assert res["precision_1m"] >= MEASURED_PRECISION_1M - PRECISION_MARGIN, res["precision_1m"]
    assert round(res["success_rate"] * TRIALS) >= MIN_SUCCESSES, res["success_rate"]
