"""Sizes of the synthetic datasets (``--preset=tiny|default|oxford``)."""
from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class Preset:
    """Dataset size.

    Attributes:
      n_worlds: distinct procedural worlds (each with its own route).
      route_length: drivable route length per world, m (clouds every 10 m over 60 m windows).
      train_traversals: drives of each route used for ``train/`` and ``clusters/``.
      test_traversals: further drives of each route, used only for ``test_models/``.
      test_spacing: metres between test clouds of a traversal.
      test_clouds: test clouds per test traversal (a stretch of the route shared by the test drives).
      cluster_pairs: total pairs in ``clusters/`` (half matching).
      kitti_sequences / kitti_frames: raw KITTI layout size (spinning sensor, ~1 m between frames).
    """
    n_worlds: int
    route_length: float
    train_traversals: int
    test_traversals: int
    test_spacing: float
    cluster_pairs: int
    test_clouds: int
    kitti_sequences: int
    kitti_frames: int
    cloud_spacing: float = 10.0
    window: float = 60.0


PRESETS = {
    # a handful of clouds of every layout, seconds
    "tiny": Preset(n_worlds=2, route_length=80.0, train_traversals=3, test_traversals=2, test_spacing=10.0,
                   cluster_pairs=16, test_clouds=2, kitti_sequences=1, kitti_frames=12),
    # 5 x 10 x 40 = 2,000 training clouds, 5 x 2 x 20 = 200 test clouds, 5,000 cluster pairs
    "default": Preset(n_worlds=5, route_length=450.0, train_traversals=10, test_traversals=2, test_spacing=10.0,
                      cluster_pairs=5000, test_clouds=20, kitti_sequences=2, kitti_frames=100),
    # Oxford size: 50 x 10 x 40 = 20,000 training clouds, 30,000 cluster pairs, 2,000 test clouds.
    # Time on the idle 2-core machine (BUILD_NOTES.md section 2): default 4 min 16 s; oxford
    # measured at 3.2 s a drive for its first 76 of 604 drives, i.e. about 35 min and ~25 GB.
    "oxford": Preset(n_worlds=50, route_length=450.0, train_traversals=10, test_traversals=2, test_spacing=10.0,
                     cluster_pairs=30000, test_clouds=20, kitti_sequences=4, kitti_frames=200),
}
