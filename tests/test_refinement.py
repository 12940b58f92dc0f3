"""featnet_jax.refinement: ICP's refinement is kept only when it helps (the guard inside
``register``: tests/test_registration_pipeline.py)."""
from __future__ import annotations

import numpy as np

from featnet_jax.refinement import IcpResult, icp_decision


def test_icp_decision_keeps_only_a_better_small_refinement():
    """One with worse fitness is not kept; a small, better refinement is."""
    T0 = np.eye(4)
    ransac = IcpResult(T0, 0.8, 0.2)
    worse = icp_decision(ransac, IcpResult(T0, 0.7, 0.1))
    assert not worse.kept and "below RANSAC's" in worse.reason
    T1 = T0.copy()
    T1[:3, 3] = [0.1, 0.0, 0.0]
    assert icp_decision(ransac, IcpResult(T1, 0.9, 0.1)).kept
