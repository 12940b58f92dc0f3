"""The preparation flags shared by register, extract and visualize
(:class:`featnet_jax.preparation.Preparation`: range crop, VoxelGrid, random subset)."""
from __future__ import annotations

from absl import flags

from featnet_jax.preparation import MAX_POINTS, VOXEL_SIZE, Preparation, PreparedCloud


def define_preparation_flags() -> None:
    """``--max_range``, ``--voxel_size`` and ``--num_points`` (defaults: as the training
    clouds)."""
    flags.DEFINE_float("max_range", 0.0, "Keep points within this distance (metres) of the "
                       "cloud frame's origin (the sensor, for raw scans); 0: no crop.")
    flags.DEFINE_float("voxel_size", VOXEL_SIZE, "VoxelGrid leaf size, metres, as the "
                       "training clouds (points of a voxel averaged); 0: no VoxelGrid.")
    flags.DEFINE_integer("num_points", MAX_POINTS, "Then keep a seeded random subset of at "
                         "most this many points per cloud (0: all points).")


def preparation_from_flags() -> Preparation:
    """The :class:`Preparation` of the parsed flags (a UserError for negative values)."""
    f = flags.FLAGS
    return Preparation(f.max_range, f.voxel_size, f.num_points)


_STEP_NAMES = {"input": "points", "range_crop": "in range", "voxel_grid": "after VoxelGrid",
               "voxel_grid_skipped": "(VoxelGrid skipped: already at its spacing)",
               "random_subset": "random subset"}


def describe_steps(steps) -> str:
    """``"121000 points -> 60000 after VoxelGrid -> 16384 random subset"`` of a
    :class:`PreparedCloud`'s ``steps`` (pairs or a dict)."""
    return " -> ".join(f"{n} {_STEP_NAMES[k]}" for k, n in dict(steps).items())


def describe_preparation(p: Preparation) -> str:
    """``"VoxelGrid 0.2 m, at most 16384 points"`` (and the range crop when on)."""
    vox = f"VoxelGrid {p.voxel_size:g} m" if p.voxel_size else "no VoxelGrid"
    sub = f"at most {p.num_points} points" if p.num_points else "all points"
    crop = f", range <= {p.max_range:g} m" if p.max_range else ""
    return f"{vox}, {sub}{crop}"


def local_origin_note(cloud: PreparedCloud) -> str:
    """``", local origin [x, y, z]"`` when the cloud was moved to a local frame, else ''."""
    return f", local origin {cloud.origin.tolist()}" if cloud.origin.any() else ""
