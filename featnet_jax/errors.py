"""User-facing errors: each names the file (or input) and the problem.

Entry points catch :class:`UserError` and print its message instead of a traceback.
"""


class UserError(Exception):
    """An error caused by the user's input or settings, not by a bug."""


class PointCloudError(UserError, ValueError):
    """A point cloud file that cannot be read, or whose contents are unusable."""


class DatasetError(UserError, ValueError):
    """A dataset folder or index file that is missing or malformed."""


class CheckpointError(UserError, FileNotFoundError):
    """Missing or unreadable weights / checkpoints."""


class RegistrationError(UserError, RuntimeError):
    """Registration could not produce a model (too few keypoints, no RANSAC model)."""
