"""featnet-jax: 3DFeat-Net (Yew & Lee, ECCV 2018) in JAX/Flax."""
from featnet_jax.config import FeatNetConfig, RansacConfig
from featnet_jax.errors import (CheckpointError, DatasetError, PointCloudError,
                                RegistrationError, UserError)

__all__ = [
    "FeatNetConfig", "RansacConfig", "UserError", "PointCloudError", "DatasetError",
    "CheckpointError", "RegistrationError",
]

try:  # the full API; modules are added as they land.
    from featnet_jax.features import Features  # noqa: F401
    from featnet_jax.inference import detect_and_describe  # noqa: F401
    from featnet_jax.io import read_point_cloud  # noqa: F401
    from featnet_jax.registration import ransac, register_features  # noqa: F401
    __all__ += ["Features", "detect_and_describe", "read_point_cloud", "ransac",
                "register_features"]
except ImportError:  # pragma: no cover - during bootstrap only
    pass
