"""The matching direction of the registration protocol (``EvalSettings.match_direction``): both
directions report the transform mapping cloud 2 into cloud 1, on a pair with a known transform."""
from __future__ import annotations

import numpy as np
import pytest

from featnet_jax.config import RansacConfig
from featnet_jax.evaluation import protocol
from featnet_jax.features import Features
from featnet_jax.geometry import make_transform, rotation_z

#: Keypoints per cloud of the fake method; cloud 2 has EXTRA more (unmatched, random descriptors).
M, EXTRA, DIM = 40, 12, 16


def _fake_features(method, points, variables, config, rng, key, cfg):
    """Keypoints = the first rows of ``points``; descriptor of row i = a fixed random code of i.

    The two clouds of the test keep the row order, so row i of each is the same world point:
    every match among the first ``M`` rows is correct, whatever the direction.
    """
    n = M + EXTRA if len(points) > 1000 else M
    codes = np.random.default_rng(7).normal(size=(M + EXTRA, DIM))
    if n > M:
        codes[M:] = np.random.default_rng(8).normal(size=(EXTRA, DIM))
    codes /= np.linalg.norm(codes, axis=1, keepdims=True)
    return Features(np.asarray(points[:n], np.float32), codes[:n].astype(np.float32),
                    np.linspace(1.0, 0.5, n, dtype=np.float32), np.zeros(n, np.float32),
                    np.ones(n, bool), np.int32(n))


@pytest.mark.parametrize("direction", protocol.MATCH_DIRECTIONS)
def test_both_directions_report_cloud2_to_cloud1(monkeypatch, direction):
    monkeypatch.setattr(protocol, "compute_features", _fake_features)
    rng = np.random.default_rng(0)
    T_2to1 = make_transform(rotation_z(0.7), [3.0, -2.0, 0.3])
    p1 = rng.uniform(-15, 15, size=(1200, 3)).astype(np.float32)
    p2 = ((p1 - T_2to1[:3, 3]) @ T_2to1[:3, :3]).astype(np.float32)   # T_2to1 maps p2 onto p1
    p1 = p1[:900]       # cloud 1 gets M keypoints, cloud 2 M + EXTRA (see _fake_features)
    rec, = protocol.evaluate_pair(p1, p2, T_2to1, ["ours"], None, None, RansacConfig(),
                                  [0, 0, 0], match_direction=direction)
    assert rec["success"]
    assert rec["rte"] < 1e-3 and rec["rre"] < 1e-2
    # matches start from the direction's first cloud: all of cloud 1's keypoints, or cloud 2's
    assert rec["num_matches"] == (M if direction == "1to2" else M + EXTRA)
    assert rec["num_inliers"] == M


def test_direction_is_checked():
    with pytest.raises(ValueError, match="match_direction"):
        protocol.EvalSettings(match_direction="both")
    assert protocol.EvalSettings().match_direction == "1to2"    # the original's

