"""The preparation flags shared by register, extract and visualize
(:class:`featnet_jax.preparation.Preparation`: range crop, VoxelGrid, random subset,
levelling)."""
from __future__ import annotations

from absl import flags

from featnet_jax.errors import UserError
from featnet_jax.levelling import MAX_TILT_DEG, parse_vector
from featnet_jax.preparation import (AUTO_MIN_TILT_DEG, LEVEL_MODES, MAX_POINTS,
                                     VIEWPOINT_MODES, VOXEL_SIZE, Preparation, PreparedCloud)


def define_preparation_flags() -> None:
    """``--max_range``, ``--voxel_size``, ``--num_points`` (defaults: as the training clouds),
    ``--level`` and ``--gravity`` (levelling of tilted clouds)."""
    flags.DEFINE_float("max_range", 0.0, "Keep points within this distance (metres) of the "
                       "cloud frame's origin (the sensor, for raw scans); 0: no crop.")
    flags.DEFINE_float("voxel_size", VOXEL_SIZE, "VoxelGrid leaf size, metres, as the "
                       "training clouds (points of a voxel averaged); 0: no VoxelGrid.")
    flags.DEFINE_integer("num_points", MAX_POINTS, "Then keep a seeded random subset of at "
                         "most this many points per cloud (0: all points).")
    flags.DEFINE_string("level", "auto", f"Levelling of tilted clouds (the network expects z "
                        f"up), one of {'|'.join(LEVEL_MODES)}: 'auto' rotates a cloud whose "
                        f"ground plane (RANSAC, normals within {MAX_TILT_DEG:g} deg of z, the "
                        f"lowest plane) is tilted by {AUTO_MIN_TILT_DEG:g} deg or more so that "
                        f"it is level; 'ground' levels by the ground plane whatever its tilt; "
                        f"'off' never levels. The transform is still given in the files' "
                        f"frames.")
    flags.DEFINE_string("gravity", None, "Gravity vector gx,gy,gz in each cloud's own frame "
                        "(pointing down, any length, e.g. 0.5,0,-9.8 from an IMU; an "
                        "accelerometer at rest reads the opposite): levels the cloud by it "
                        "instead of by its ground plane (with --level=auto). register: the "
                        "source's, and the target's unless --gravity_tgt.")
    flags.DEFINE_string("viewpoint", "auto", f"Where each cloud's sensor stood, for the "
                        f"free-space check of the trust rule, one of {'|'.join(VIEWPOINT_MODES)} "
                        f"or x,y,z metres in the cloud's frame: 'auto' takes the frame's origin "
                        f"when the cloud looks like one scan seen from it (a raw scan), "
                        f"'origin' always, 'none' never (an accumulated map).")


def preparation_from_flags(gravity_flag: str = "gravity") -> Preparation:
    """The :class:`Preparation` of the parsed flags (a UserError naming the flag for negative
    values, an unknown ``--level`` or a bad ``--gravity``); ``gravity_flag``: the flag whose
    vector is used (register's target: ``gravity_tgt``, falling back to ``--gravity``)."""
    f = flags.FLAGS
    if f.level not in LEVEL_MODES:
        raise UserError(f"--level={f.level!r}: one of {', '.join(LEVEL_MODES)}")
    name = gravity_flag if f[gravity_flag].value is not None else "gravity"
    gravity = None if f[name].value is None else parse_vector(f[name].value, f"--{name}")
    if gravity is not None and f.level != "auto":
        raise UserError(f"--{name} levels the clouds by the given vector, --level={f.level} "
                        f"says otherwise: pass one of them")
    viewpoint = f.viewpoint
    if viewpoint not in VIEWPOINT_MODES:
        parts = [v.strip() for v in str(viewpoint).split(",")]
        try:
            viewpoint = tuple(float(v) for v in parts)
        except ValueError:
            viewpoint = ()
        if len(viewpoint) != 3:
            raise UserError(f"--viewpoint={f.viewpoint!r}: one of {', '.join(VIEWPOINT_MODES)} "
                            "or three numbers x,y,z (metres, the cloud's frame)")
    return Preparation(f.max_range, f.voxel_size, f.num_points, f.level, gravity, viewpoint)


_STEP_NAMES = {"input": "points", "range_crop": "in range", "voxel_grid": "after VoxelGrid",
               "voxel_grid_skipped": "(VoxelGrid skipped: already at its spacing)",
               "random_subset": "random subset"}


def describe_steps(steps) -> str:
    """``"121000 points -> 60000 after VoxelGrid -> 16384 random subset"`` of a
    :class:`PreparedCloud`'s ``steps`` (pairs or a dict)."""
    return " -> ".join(f"{n} {_STEP_NAMES[k]}" for k, n in dict(steps).items())


def describe_preparation(p: Preparation) -> str:
    """``"VoxelGrid 0.2 m, at most 16384 points, levelling auto"`` (and the range crop when
    on)."""
    vox = f"VoxelGrid {p.voxel_size:g} m" if p.voxel_size else "no VoxelGrid"
    sub = f"at most {p.num_points} points" if p.num_points else "all points"
    crop = f", range <= {p.max_range:g} m" if p.max_range else ""
    level = (f"levelling by gravity {p.gravity}" if p.gravity is not None
             else f"levelling {p.level}" + (f" (from {AUTO_MIN_TILT_DEG:g} deg)"
                                            if p.level == "auto" else ""))
    return f"{vox}, {sub}{crop}, {level}"


def levelling_note(cloud: PreparedCloud) -> str:
    """``"; levelled: tilt 9.87 deg (ground plane, 41% of points)"`` / ``"; not levelled:
    REASON"`` (:meth:`featnet_jax.levelling.Levelling.describe`), '' without a levelling."""
    return "" if cloud.levelling is None else f"; {cloud.levelling.describe()}"


def local_origin_note(cloud: PreparedCloud) -> str:
    """``", local origin [x, y, z]"`` when the cloud was moved to a local frame, else ''."""
    return f", local origin {cloud.origin.tolist()}" if cloud.origin.any() else ""
