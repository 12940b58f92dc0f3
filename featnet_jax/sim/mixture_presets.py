"""Sizes and domain randomisation of the training mixture (``sim/mixture.py``,
``experiments.make_mixture --preset=tiny|default``); no JAX, no open3d (``sim/completion.py``
names a preset from a settings file)."""
from __future__ import annotations

import dataclasses
import json


@dataclasses.dataclass(frozen=True)
class Randomisation:
    """Domain randomisation of a scan (each drawn per visit).

    Attributes:
      noise_scale: range noise times uniform in this range.
      dropout: the share of rays lost, uniform in this range.
      thin_probability / keep_share: with this probability, keep a random share (uniform in
        ``keep_share``) of the returns before the voxel grid: sparser sensors, longer ranges.
      ground_probability / ground_keep: with this probability, keep only a random share
        (uniform in ``ground_keep``) of the ground returns: the ground share of real clouds
        (38 % on the real Oxford pair) is below the simulator's.
      integration_s: the Livox accumulation, s, uniform in this range (Livox: 0.1-1 s).
    """
    noise_scale: tuple = (0.5, 2.0)
    dropout: tuple = (0.0, 0.3)
    thin_probability: float = 0.4
    keep_share: tuple = (0.3, 1.0)
    ground_probability: float = 0.5
    ground_keep: tuple = (0.2, 1.0)
    integration_s: tuple = (0.1, 1.0)


@dataclasses.dataclass(frozen=True)
class MixtureConfig:
    """Size of a mixture.

    Attributes:
      routes: single-scan routes. poses_per_route: poses per visit of a route.
      pose_spacing: metres between consecutive poses of one visit (uniform in this range).
      push_broom_worlds / push_broom_traversals / push_broom_route: push-broom street worlds,
        drives of each and route length, m (clouds every 10 m over 60 m windows).
      cluster_pairs_per_route: validation cluster pairs drawn per route (half matching).
      randomisation: :class:`Randomisation`.
    """
    routes: int = 120
    poses_per_route: int = 6
    pose_spacing: tuple = (2.0, 4.0)
    push_broom_worlds: int = 6
    push_broom_traversals: int = 3
    push_broom_route: float = 200.0
    cluster_pairs_per_route: int = 8
    randomisation: Randomisation = Randomisation()


#: ``--preset`` of ``experiments.make_mixture``.
MIXTURE_PRESETS = {
    "tiny": MixtureConfig(routes=4, poses_per_route=3, push_broom_worlds=1,
                          push_broom_traversals=2, push_broom_route=80.0,
                          cluster_pairs_per_route=4),
    "default": MixtureConfig(),
}


def plain_config(cfg: MixtureConfig) -> dict:
    """``cfg`` as its settings file records it (JSON-normalised)."""
    return json.loads(json.dumps(dataclasses.asdict(cfg), sort_keys=True))


def preset_name(config: dict | None) -> str | None:
    """The name in :data:`MIXTURE_PRESETS` of a mixture's recorded ``config`` (its settings
    file), or None for a config built in Python."""
    return next((n for n, p in MIXTURE_PRESETS.items() if plain_config(p) == config), None)
