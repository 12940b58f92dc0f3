"""Spinning multi-beam Lidars as :class:`~featnet_jax.sim.sensors.Spinning` instances.

Datasheet facts (channels, vertical field, horizontal resolution at 10 Hz, range, range noise):

- Velodyne VLP-16 (Puck): 16 channels, +15 to -15 deg (2 deg apart), 0.1-0.4 deg azimuth
  (0.2 deg at 10 Hz), up to 100 m, +-3 cm typical accuracy.
- Velodyne HDL-32E: 32 channels, +10.67 to -30.67 deg (1.33 deg apart), ~0.16 deg azimuth at 10 Hz
  (~695,000 points/s), up to 100 m, < 2 cm typical accuracy.
- Velodyne HDL-64E: :class:`Spinning`'s defaults (as in KITTI).
- Ouster OS1: 32/64/128 evenly spaced beams over 45 deg (+-22.5 deg), 512/1024/2048 columns,
  10-20 Hz, 0.8-120 m (80 % target), 40 m at 10 %, +-1.5-3 cm (1 sigma) repeatability.
- Ouster OS0: 32/64/128 evenly spaced beams over 90 deg (+-45 deg), 512/1024/2048 columns,
  about 50 m (80 % target), about 15 m at 10 %, +-1.5-5 cm.

``remission_range`` (range of a 10 % target, :func:`~featnet_jax.sim.sensors.detect_returns`) is
the datasheet's where given, else max range / 2.8 (an 80 % target then reaches max range).
"""
from __future__ import annotations

from featnet_jax.sim.sensors import Spinning

VLP16 = Spinning(n_beams=16, elev_max_deg=15.0, elev_min_deg=-15.0, az_step_deg=0.2,
                 max_range=100.0, noise_std=0.03, remission_range=35.0)
HDL32E = Spinning(n_beams=32, elev_max_deg=10.67, elev_min_deg=-30.67, az_step_deg=0.16,
                  max_range=100.0, noise_std=0.02, remission_range=35.0)
HDL64E = Spinning()
OS1_64 = Spinning(n_beams=64, elev_max_deg=22.5, elev_min_deg=-22.5, az_step_deg=360.0 / 1024,
                  max_range=120.0, min_range=0.8, noise_std=0.02, remission_range=40.0)
OS1_128 = Spinning(n_beams=128, elev_max_deg=22.5, elev_min_deg=-22.5, az_step_deg=360.0 / 1024,
                   max_range=120.0, min_range=0.8, noise_std=0.02, remission_range=40.0)
OS0_128 = Spinning(n_beams=128, elev_max_deg=45.0, elev_min_deg=-45.0, az_step_deg=360.0 / 1024,
                   max_range=50.0, min_range=0.3, noise_std=0.03, remission_range=15.0)
