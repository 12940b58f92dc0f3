"""featnet-jax: 3DFeat-Net (Yew & Lee, ECCV 2018) in JAX/Flax.

Weakly supervised 3D keypoint detector and descriptor for Lidar point-cloud registration::

    import featnet_jax as fj
    variables, config = fj.load_default()          # shipped weights, no download
    cloud = fj.read_point_cloud("scan.bin")        # (N, 3) float32 points, metres
    feats = fj.detect_and_describe(variables, cloud.points, config=config)
"""
from featnet_jax.config import FeatNetConfig, RansacConfig
from featnet_jax.errors import (CheckpointError, DatasetError, PointCloudError,
                                RegistrationError, UserError)
from featnet_jax.features import Features
from featnet_jax.inference import detect_and_describe, nms
from featnet_jax.io import clean_points, read_point_cloud
from featnet_jax.pretrained import load_default, load_variables
from featnet_jax.registration import match_descriptors, ransac, register_features

__all__ = [
    "FeatNetConfig", "RansacConfig", "UserError", "PointCloudError", "DatasetError",
    "CheckpointError", "RegistrationError", "Features", "detect_and_describe", "nms",
    "read_point_cloud", "clean_points", "load_default", "load_variables", "match_descriptors",
    "ransac", "register_features",
]
