"""Static terrestrial (survey) laser scanner on a tripod.

Datasheet facts of the class (phase-based / pulsed survey scanners such as FARO Focus or
Leica RTC360): 360 deg horizontal x 300 deg vertical field (everything but a 60 deg cone under the
tripod), angular steps down to a few hundredths of a degree, about 0.5-130 m range, range noise of
a millimetre or two at 10 m.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from featnet_jax.sim.sensors import DROPOUT, MastMounted


@dataclasses.dataclass(frozen=True)
class Terrestrial(MastMounted):
    """Panorama: azimuths every ``step_deg`` over 360 deg, elevations every ``step_deg`` from
    ``90 - vertical_fov_deg / 2`` (-60 deg) to the zenith; the pattern is fixed (``rng`` unused).
    The default step of 0.1 deg casts about 5.4 million rays."""
    step_deg: float = 0.1
    vertical_fov_deg: float = 300.0
    min_range: float = 0.6
    max_range: float = 130.0
    remission_range: float = 50.0
    noise_std: float = 0.002
    dropout: float = DROPOUT
    mount_z: float = 1.5
    mount_pitch_deg: float = 0.0
    mount_roll_deg: float = 0.0

    def pattern(self, rng: np.random.Generator | None = None) -> np.ndarray:
        """``(elevations * azimuths, 3)`` unit directions, sensor frame, elevation-major."""
        el = np.radians(np.arange(90.0 - self.vertical_fov_deg / 2, 90.0 + 1e-9, self.step_deg))
        az = np.radians(np.arange(0.0, 360.0, self.step_deg))
        ee, aa = np.meshgrid(el, az, indexing="ij")
        return np.stack([np.cos(ee) * np.cos(aa), np.cos(ee) * np.sin(aa), np.sin(ee)], -1).reshape(-1, 3)


SURVEY_SCANNER = Terrestrial()
