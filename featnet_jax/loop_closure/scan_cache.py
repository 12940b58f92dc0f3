"""The features of a drive's scans, computed once and kept on disk beside the run.

One ``.npz`` per scan (``features/<index>.npz``) holds the cloud as prepared (local float32
points, origin, levelling, preparation steps) and its keypoints and descriptors: what
:func:`featnet_jax.pipeline.register_described` needs to register any pair later. Files are
written atomically (a temporary name, then a rename), so a killed run leaves only whole files
and a rerun computes just the missing ones. ``features/settings.json`` records what the
features depend on (weights, network settings, preparation, seed); a rerun with other settings
is refused rather than mixing features of two models.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from featnet_jax.errors import UserError
from featnet_jax.features import Features
from featnet_jax.levelling import Levelling
from featnet_jax.pipeline import Described
from featnet_jax.preparation import PreparedCloud

#: The cache folder under a run's output folder, and its settings file.
FEATURES_DIR = "features"
SETTINGS_FILE = "settings.json"
#: Bumped when the file layout changes.
VERSION = 1


def scan_file(cache_dir: str | os.PathLike, index: int) -> Path:
    """The cache file of scan ``index``: ``cache_dir/000123.npz``."""
    return Path(cache_dir) / f"{index:06d}.npz"


def settings_difference(path: str | os.PathLike, settings: dict[str, Any],
                        overwrite: bool = False) -> str | None:
    """Record ``settings`` (JSON-able) in ``path`` when it is absent (or ``overwrite``), else
    compare them with those there: None when the same, otherwise the first differing key as
    ``"key: OLD there, NEW now"``. Written atomically."""
    path = Path(path)
    settings = json.loads(json.dumps(settings))
    if path.exists() and not overwrite:
        old = json.loads(path.read_text())
        if old == settings:
            return None
        key = sorted(k for k in set(old) | set(settings) if old.get(k) != settings.get(k))[0]
        return f"{key}: {old.get(key)!r} there, {settings.get(key)!r} now"
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(settings, indent=1))
    os.replace(tmp, path)
    return None


def check_settings(cache_dir: str | os.PathLike, settings: dict[str, Any]) -> None:
    """Write ``settings`` (JSON-able) as the cache's settings, or check that an existing cache
    was made with the same ones; :class:`UserError` naming the first difference otherwise."""
    diff = settings_difference(Path(cache_dir) / SETTINGS_FILE, {"version": VERSION, **settings})
    if diff:
        raise UserError(f"{cache_dir}: features cached with other settings ({diff}); use "
                        "another --output_dir or delete that folder")


def save(path: str | os.PathLike, described: Described) -> None:
    """Write one scan's :class:`~featnet_jax.pipeline.Described` to ``path`` (atomically)."""
    path = Path(path)
    cloud, f = described.cloud, described.features
    lv = cloud.levelling
    arrays = {"points": cloud.points, "origin": cloud.origin,
              "steps": np.asarray(json.dumps(list(cloud.steps))),
              **{f"features_{name}": np.asarray(value) for name, value in f._asdict().items()}}
    if cloud.viewpoint is not None:
        arrays["viewpoint"] = np.asarray(cloud.viewpoint, np.float64)
    if lv is not None:
        arrays.update(levelling_rotation=lv.rotation, levelling_normal=lv.normal,
                      levelling_numbers=np.array([lv.tilt_deg, lv.inlier_share, lv.height]),
                      levelling_text=np.asarray(json.dumps([lv.method, lv.reason])))
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


def load(path: str | os.PathLike) -> Described:
    """The :class:`~featnet_jax.pipeline.Described` scan that :func:`save` wrote to ``path``;
    :class:`UserError` when the file is missing or unreadable."""
    try:
        with np.load(path) as z:
            levelling = None
            if "levelling_rotation" in z:
                tilt, share, height = (float(v) for v in z["levelling_numbers"])
                method, reason = json.loads(str(z["levelling_text"]))
                levelling = Levelling(z["levelling_rotation"], tilt, z["levelling_normal"], share,
                                      method, reason, height)
            steps = tuple((str(a), int(b)) for a, b in json.loads(str(z["steps"])))
            viewpoint = z["viewpoint"] if "viewpoint" in z else None
            cloud = PreparedCloud(z["points"], z["origin"], steps, levelling, viewpoint)
            features = Features(*(z[f"features_{name}"] for name in Features._fields))
    except (OSError, KeyError, ValueError) as e:
        raise UserError(f"{path}: not a readable feature cache file ({e}); delete it and rerun "
                        "to recompute it") from None
    return Described(cloud, features)


def missing(cache_dir: str | os.PathLike, count: int) -> list[int]:
    """Indices ``0 .. count - 1`` whose cache file does not exist yet."""
    return [i for i in range(count) if not scan_file(cache_dir, i).exists()]
