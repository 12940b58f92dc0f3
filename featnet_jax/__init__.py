"""featnet-jax: 3DFeat-Net (Yew & Lee, ECCV 2018) in JAX/Flax.

Weakly supervised 3D keypoint detector and descriptor for Lidar point-cloud registration::

    import featnet_jax as fj
    variables, config = fj.load_default()          # shipped weights, no download
    fj.available_weights()                         # their names: fj.load_named("default")
    cloud = fj.read_point_cloud("scan.bin")        # (N, 3) float64 points, metres
    feats = fj.detect_and_describe(variables, cloud.points.astype("float32"), config=config)
    result = fj.register(fj.read_point_cloud("a.bin").points,
                         fj.read_point_cloud("b.bin").points, variables, config)
    result.transform    # (4, 4) float64: a.bin's points into b.bin's frame (VoxelGrid 0.2 m,
    result.success      # at most 16,384 points: fj.Preparation); False when not trusted

Importing the package turns on JAX's persistent compilation cache in the folder the command
lines use (``featnet_jax.compilation_cache``), unless ``jax_compilation_cache_dir`` is set
already or ``FEATNET_JAX_COMPILATION_CACHE=none``: a later process loads what an earlier one
compiled. ``fj.enable_compilation_cache(path)`` moves it (``"none"``: off).
"""
from featnet_jax.compilation_cache import enable_compilation_cache, enable_default_cache
from featnet_jax.config import FeatNetConfig, RansacConfig
from featnet_jax.errors import (CheckpointError, DatasetError, PointCloudError,
                                RegistrationError, UserError)
from featnet_jax.features import Features
from featnet_jax.inference import detect_and_describe
from featnet_jax.io import clean_points, load_cloud, read_point_cloud
from featnet_jax.pipeline import PairRegistration, register
from featnet_jax.preparation import Preparation
from featnet_jax.pretrained import available_weights, load_default, load_named, load_variables
from featnet_jax.registration import match_descriptors, ransac, register_features
from featnet_jax.suppression import nms

__all__ = [
    "FeatNetConfig", "RansacConfig", "UserError", "PointCloudError", "DatasetError",
    "CheckpointError", "RegistrationError", "Features", "detect_and_describe", "nms",
    "read_point_cloud", "clean_points", "load_default", "load_named", "available_weights",
    "load_variables", "match_descriptors",
    "ransac", "register_features", "load_cloud", "register", "PairRegistration", "Preparation",
    "enable_compilation_cache",
]

enable_default_cache()
