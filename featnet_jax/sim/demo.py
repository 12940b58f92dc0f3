"""The seeded demo pair of ``register --demo``: two push-broom drives of one small simulated world.

Each drive scans the whole route; one cloud is cut from each near the same place (the second
starts :data:`STEP` metres further along), as ``experiments.make_synthetic`` cuts its test
clouds, and both are then augmented as in the test protocol (random yaw, random downsampling;
:func:`featnet_jax.evaluation.protocol.prepare_cloud`).
"""
from __future__ import annotations

import numpy as np

from featnet_jax.evaluation.protocol import augmented_ground_truth, prepare_cloud
from featnet_jax.geometry import make_transform
from featnet_jax.sim.generate import MARGIN, TEST_POINTS, scan_stream, scan_windows
from featnet_jax.sim.world import build_world

#: How the pair is made (``register --demo`` prints it beside the clouds' names).
DESCRIPTION = "simulator, two drives of one world"
#: Drivable route of the demo world, metres (road of ``MARGIN`` metres before and after it).
ROUTE_LENGTH = 70.0
#: Route scanned beyond the route's ends by each drive, metres.
SCAN_SLACK = 1.0
#: Route distance past the margin where the target cloud's window starts, metres.
START = 5.0
#: The source cloud's window starts this much further along the route, metres.
STEP = 3.0
#: Route length scanned into one cloud, metres.
WINDOW = 60.0
#: Last entry of the augmentation's seed (``[seed, AUGMENT_STREAM]``; the drives use 1 and 2).
AUGMENT_STREAM = 99


def _two_drives(seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(cloud 1 (N1, 3), cloud 2 (N2, 3), T (4, 4) mapping cloud 2 into cloud 1)``, each cloud
    in its local frame (the world's axes at its centre), metres."""
    world = build_world(int(np.random.SeedSequence([seed, 0]).generate_state(1)[0]),
                        ROUTE_LENGTH, MARGIN)
    out = []
    for j in range(2):
        rng = np.random.default_rng([seed, 1 + j])
        stream = scan_stream(world, rng, MARGIN - SCAN_SLACK, MARGIN + ROUTE_LENGTH + SCAN_SLACK)
        cloud, centre = next(scan_windows(stream, [MARGIN + START + STEP * j], WINDOW))
        out.append((cloud[:, :3], np.asarray(centre, np.float64)))
    (c1, o1), (c2, o2) = out
    return c1, c2, make_transform(np.eye(3), o2 - o1)


def demo_pair(seed: int = 0, num_points: int = TEST_POINTS
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A seeded simulated pair to register (the same pair for the same seed).

    Args:
      seed: seed of the world, the drives and the augmentation.
      num_points: each cloud is randomly downsampled to this many points (paper: 16,384).
    Returns:
      ``(src (N1, 3) float32, tgt (N2, 3) float32, T (4, 4) float64)``, metres; ``T`` is the
      ground truth mapping ``src`` into ``tgt``'s frame.
    """
    tgt, src, T = _two_drives(seed)
    rng = np.random.default_rng([seed, AUGMENT_STREAM])
    tgt, R_tgt = prepare_cloud(np.asarray(tgt, np.float32), rng, num_points)
    src, R_src = prepare_cloud(np.asarray(src, np.float32), rng, num_points)
    return src, tgt, augmented_ground_truth(np.asarray(T, np.float64), R_tgt, R_src)
