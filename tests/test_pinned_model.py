"""The shipped model, pinned: the real Oxford example pair through the evaluation protocol.

Three seeded trials (``EvalSettings(trials=3, seed=0)``: each cloud randomly rotated about z and
downsampled to 16,384 points, M = 1,024 keypoints, RANSAC 1.0 m / 99 % / cap 10,000, matching in
the original's direction ``1to2``) with the weights in ``featnet_jax/weights``.

Measured when this test was written (the shipped ``default`` weights, 2-core Xeon CPU, jax 0.10.2):
precision at 1 m 16.92 % (370 of 2,187 overlapping keypoints of cloud 1; per trial 16.3 %,
16.0 %, 18.5 %), success 3 of 3 (RTE 0.05-0.09 m, RRE 0.5-0.8 deg), 3,200 RANSAC iterations on
average. The test fails when

* precision at 1 m < 16.92 % - 3.0 points (``PRECISION_MARGIN``): a single trial of the pair
  varies between 15.4 % and 18.5 % over seeds 0-9, so 3 points absorb numerical differences
  between CPUs and library versions, while random weights give a few per cent;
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
MEASURED_PRECISION_1M = 0.1692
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
