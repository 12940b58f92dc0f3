"""Solid-state, non-repetitive Livox-style rosette (Risley prism pair).

Datasheet facts, Livox Mid-40: 38.4 deg circular field of view, 100,000 points/s, 260 m at 80 %
and 90 m at 10 % reflectivity, range random error (1 sigma) < 2 cm at 20 m; the non-repetitive
pattern covers more of the field the longer it integrates (Livox: ~0.1 s to ~1 s).
"""
from __future__ import annotations

import dataclasses

import numpy as np

from featnet_jax.sim.sensors import DROPOUT, MastMounted

#: Rotation rates of the two prisms, Hz: opposite senses, incommensurate (no repeat in seconds).
PRISM_HZ = (121.7, -73.35)
#: Start times of the pattern are drawn in [0, PHASE_SPAN) s (a scan starts anywhere in it).
PHASE_SPAN = 1000.0


@dataclasses.dataclass(frozen=True)
class Rosette(MastMounted):
    """Rosette of ``point_rate * integration_s`` rays about the sensor's x axis (forward).

    The deflection of two counter-rotating prisms adds two equal vectors of half the field's
    radius: ``(a, b) = fov/4 * (e^{i w1 t} + e^{i w2 t})``, an angle from the boresight up to
    ``fov_deg / 2``; ``integration_s`` is the accumulation window (0.1-1 s: the longer, the
    denser). The start time is drawn from the ``rng``.
    """
    fov_deg: float = 38.4
    point_rate: float = 100_000.0
    integration_s: float = 0.1
    min_range: float = 1.0
    max_range: float = 260.0
    remission_range: float = 90.0
    noise_std: float = 0.02
    dropout: float = DROPOUT
    mount_z: float = 1.5
    mount_pitch_deg: float = 0.0
    mount_roll_deg: float = 0.0

    def pattern(self, rng: np.random.Generator) -> np.ndarray:
        """``(round(point_rate * integration_s), 3)`` unit directions, sensor frame."""
        n = int(round(self.point_rate * self.integration_s))
        t = rng.uniform(0.0, PHASE_SPAN) + np.arange(n) / self.point_rate
        w1, w2 = 2 * np.pi * np.asarray(PRISM_HZ)
        quarter = np.radians(self.fov_deg) / 4
        a = quarter * (np.cos(w1 * t) + np.cos(w2 * t))
        b = quarter * (np.sin(w1 * t) + np.sin(w2 * t))
        theta = np.hypot(a, b)           # angle from the boresight
        phi = np.arctan2(b, a)
        return np.c_[np.cos(theta), np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi)]


LIVOX_MID40 = Rosette()
