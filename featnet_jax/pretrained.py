"""Saving and loading FeatNet weights (``{'params', 'batch_stats'}``) with their config.

A weights directory holds, for each name NAME (``default`` unless exported otherwise),

* ``NAME.msgpack``: ``flax.serialization.to_bytes({'params': ..., 'batch_stats': ...})``;
* ``NAME_config.json``: ``{"config": FeatNetConfig fields, "metadata": {...}}`` (a flat
  dict of FeatNetConfig fields is accepted too).

The package ships its weights in ``featnet_jax/weights/``, by name: :func:`available_weights`
lists the names present, :func:`load_named` loads one, :func:`load_default` the ``default`` one.
``featnet_jax/weights/SHA256SUMS`` (``sha256sum``'s format) holds the SHA-256 digest of every
shipped file: a named file that differs from its digest (e.g. written over by ``export_weights
--overwrite``) still loads, with a :class:`ModifiedWeightsWarning` saying that it is not the
shipped file (:func:`modified_files`).
:func:`load_variables` also reads the Orbax checkpoints of a training run (a workdir, its
``checkpoints/`` or a phase/step folder) through ``featnet_jax.checkpointing.restore_variables``.
Problems raise :class:`featnet_jax.errors.CheckpointError` naming the path and the problem.
"""
from __future__ import annotations

import hashlib
import json
import os
import re
import warnings
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from featnet_jax.config import FeatNetConfig
from featnet_jax.errors import CheckpointError
from featnet_jax.model import FeatNet

#: The name of the weights that load without a name (the shipped product default).
DEFAULT_NAME = "default"
#: What a weights name may be: it names files, so a plain word of letters, digits, '_' and '-'.
NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]*")
WEIGHTS_SUFFIX = ".msgpack"
CONFIG_SUFFIX = "_config.json"
WEIGHTS_FILE = DEFAULT_NAME + WEIGHTS_SUFFIX
CONFIG_FILE = DEFAULT_NAME + CONFIG_SUFFIX
DEFAULT_WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
#: The file in a weights folder with the SHA-256 digest of each file shipped there
#: (``sha256sum``'s format: ``cd featnet_jax/weights && sha256sum -c SHA256SUMS`` checks them).
DIGESTS_FILE = "SHA256SUMS"


class ModifiedWeightsWarning(UserWarning):
    """Named weights whose files differ from the digests shipped beside them."""


def weights_files(name: str) -> tuple[str, str]:
    """``(NAME.msgpack, NAME_config.json)``: the file names of the weights called ``name``.

    Raises CheckpointError when ``name`` is not a plain name (:data:`NAME_PATTERN`).
    """
    if not isinstance(name, str) or not NAME_PATTERN.fullmatch(name):
        raise CheckpointError(f"weights name {name!r} is not a plain name (letters, digits, "
                              "'_' and '-', starting with a letter or digit)")
    return name + WEIGHTS_SUFFIX, name + CONFIG_SUFFIX


def _plain(tree: Any, leaf=np.asarray) -> Any:
    """FrozenDict / nested mappings of arrays -> nested dicts of ``leaf(array)``."""
    tree = serialization.to_state_dict(tree)
    if isinstance(tree, dict):
        return {str(k): _plain(v, leaf) for k, v in tree.items()}
    return leaf(tree)


def save_variables(directory: str | os.PathLike, variables: Any, config: FeatNetConfig,
                   metadata: dict[str, Any] | None = None, name: str = DEFAULT_NAME) -> Path:
    """Write ``NAME.msgpack`` and ``NAME_config.json`` into ``directory`` (created).

    Args:
      directory: output folder.
      variables: ``{'params': ..., 'batch_stats': ...}`` (dicts or FrozenDicts of arrays);
        ``batch_stats`` may be absent (saved as empty).
      config: the :class:`FeatNetConfig` the variables belong to.
      metadata: optional JSON-serialisable dict (e.g. training run, step, validation FPR@95).
      name: the weights' name NAME (:func:`weights_files`); ``default`` is what a weights
        folder given as a path loads.

    Returns:
      The directory path.
    """
    directory = Path(directory)
    weights_name, config_name = weights_files(name)
    if "params" not in variables:
        raise CheckpointError(f"{directory}: variables to save lack 'params' "
                              f"(got keys {sorted(variables)})")
    tree = {"params": _plain(variables["params"]),
            "batch_stats": _plain(variables.get("batch_stats", {}))}
    directory.mkdir(parents=True, exist_ok=True)
    (directory / weights_name).write_bytes(serialization.to_bytes(tree))
    doc = {"config": config.to_dict(), "metadata": dict(metadata or {})}
    (directory / config_name).write_text(json.dumps(doc, indent=2, sort_keys=True, default=str)
                                         + "\n")
    return directory


def _read_config(path: Path) -> FeatNetConfig:
    if not path.is_file():
        raise CheckpointError(f"{path}: config file not found (the weights need their "
                              f"{path.name} beside them)")
    try:
        doc = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{path}: corrupt config file, not valid JSON ({e})") from None
    if not isinstance(doc, dict):
        raise CheckpointError(f"{path}: config file must hold a JSON object")
    fields = doc.get("config", doc) if isinstance(doc.get("config"), dict) else {
        k: v for k, v in doc.items() if k != "metadata"}
    try:
        return FeatNetConfig.from_dict(fields)
    except (ValueError, TypeError) as e:
        raise CheckpointError(f"{path}: invalid FeatNetConfig ({e})") from None


def read_metadata(directory: str | os.PathLike) -> dict[str, Any]:
    """The ``metadata`` dict saved by :func:`save_variables` (``{}`` when none): of a weights
    folder's ``default`` weights, or of a ``NAME.msgpack`` file."""
    path = Path(directory)
    path = path / CONFIG_FILE if path.is_dir() else path.with_name(
        path.stem + CONFIG_SUFFIX)
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{path}: cannot read the config/metadata file ({e})") from None
    return dict(doc.get("metadata", {})) if isinstance(doc, dict) else {}


def _read_msgpack(path: Path) -> dict[str, Any]:
    try:
        tree = serialization.msgpack_restore(path.read_bytes())
    except OSError as e:
        raise CheckpointError(f"{path}: cannot read the weights file ({e.strerror})") from None
    except Exception as e:  # msgpack raises several unrelated exception types
        raise CheckpointError(f"{path}: corrupt weights file, not a valid flax msgpack "
                              f"({type(e).__name__}: {e})") from None
    if not isinstance(tree, dict) or not isinstance(tree.get("params"), dict):
        raise CheckpointError(f"{path}: weights file does not hold a {{'params', "
                              f"'batch_stats'}} dict")
    return {"params": tree["params"], "batch_stats": tree.get("batch_stats") or {}}


def check_variables(variables: dict[str, Any], config: FeatNetConfig, source: str) -> None:
    """Raise CheckpointError if ``variables`` do not fit ``FeatNet(config)`` (names/shapes).

    Uses ``jax.eval_shape`` of the model's ``init`` (no computation).
    """
    dummy = jax.ShapeDtypeStruct((1, config.nsample, 3), jnp.float32)
    expected = jax.eval_shape(lambda x: FeatNet(config).init(jax.random.key(0), x, False),
                              dummy)
    exp = {jax.tree_util.keystr(p): tuple(v.shape)
           for p, v in jax.tree_util.tree_leaves_with_path(_plain(expected, leaf=lambda x: x))}
    got = {jax.tree_util.keystr(p): tuple(np.shape(v))
           for p, v in jax.tree_util.tree_leaves_with_path(variables)}
    missing = sorted(set(exp) - set(got))
    unexpected = sorted(set(got) - set(exp))
    wrong = sorted(k for k in set(exp) & set(got) if exp[k] != got[k])
    if missing or unexpected or wrong:
        parts = []
        if missing:
            parts.append(f"missing {missing[:5]}{' ...' if len(missing) > 5 else ''}")
        if unexpected:
            parts.append(f"unexpected {unexpected[:5]}{' ...' if len(unexpected) > 5 else ''}")
        if wrong:
            parts.append("wrong shapes " + ", ".join(f"{k}: {got[k]} != {exp[k]}"
                                                     for k in wrong[:5]))
        raise CheckpointError(f"{source}: weights do not match the model of its config ("
                              + "; ".join(parts) + ")")


def load_variables(path: str | os.PathLike, check: bool = True
                   ) -> tuple[dict[str, Any], FeatNetConfig]:
    """Load weights and their config.

    Args:
      path: a weights directory (with ``default.msgpack`` + ``default_config.json``), a
        ``.msgpack`` file (its config is ``<stem>_config.json`` beside it), or an Orbax
        checkpoint folder of a training run (read by ``featnet_jax.checkpointing``: its best
        checkpoint by validation FPR@95, or its latest, with a warning, when the run had no
        validation set; a step folder gives that step).
      check: verify that names and shapes fit ``FeatNet(config)``.

    Returns:
      ``(variables, config)``: ``{'params': ..., 'batch_stats': ...}`` as nested dicts of
      ``jnp`` arrays, and the :class:`FeatNetConfig`.

    Raises:
      CheckpointError: missing, corrupt or mismatched files.
    """
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path}: weights not found (no such file or directory)")
    if path.is_dir():
        if not (path / WEIGHTS_FILE).is_file():
            return _load_training_checkpoint(path, check)
        weights, cfg_path = path / WEIGHTS_FILE, path / CONFIG_FILE
    else:
        if path.suffix != ".msgpack":
            raise CheckpointError(f"{path}: not a weights file (expected a .msgpack file or a "
                                  "weights / checkpoint directory)")
        weights, cfg_path = path, path.with_name(path.stem + CONFIG_SUFFIX)
    config = _read_config(cfg_path)
    variables = _read_msgpack(weights)
    if check:
        check_variables(variables, config, str(weights))
    return jax.tree_util.tree_map(jnp.asarray, variables), config


def _load_training_checkpoint(path: Path, check: bool):
    # lazy: checkpointing imports Orbax (~0.3 s), needed only for training workdirs, not for
    # the shipped weights every command line loads
    from featnet_jax import checkpointing

    try:
        # best by validation FPR@95; the latest, with a warning, for a run without validation
        variables, config = checkpointing.restore_variables(path, which="best")
    except CheckpointError as e:
        raise CheckpointError(f"{path}: no {WEIGHTS_FILE} here, and not a training "
                              f"checkpoint either: {e}") from None
    except Exception as e:  # Orbax / msgpack errors of a damaged checkpoint
        raise CheckpointError(f"{path}: unreadable training checkpoint "
                              f"({type(e).__name__}: {e})") from None
    variables = {"params": _plain(variables["params"]),
                 "batch_stats": _plain(variables.get("batch_stats", {}))}
    if check:
        check_variables(variables, config, str(path))
    return jax.tree_util.tree_map(jnp.asarray, variables), config


def available_weights(directory: str | os.PathLike | None = None) -> tuple[str, ...]:
    """The names of the weights in ``directory`` (default: the package's
    ``featnet_jax/weights/``): every NAME with both ``NAME.msgpack`` and ``NAME_config.json``
    there, ``default`` first, the others sorted. ``()`` when there are none."""
    directory = Path(DEFAULT_WEIGHTS_DIR if directory is None else directory)
    names = sorted(p.stem for p in directory.glob("*" + WEIGHTS_SUFFIX) if p.is_file()
                   and NAME_PATTERN.fullmatch(p.stem)
                   and (directory / (p.stem + CONFIG_SUFFIX)).is_file())
    return tuple(sorted(names, key=lambda n: n != DEFAULT_NAME))   # stable: default first


def display_path(path: Path) -> str:
    """``featnet_jax/weights/NAME.msgpack`` for a file of the package's weights folder (as the
    user knows it, wherever the package is installed), else the path itself."""
    if path.parent.resolve() == Path(DEFAULT_WEIGHTS_DIR).resolve():
        return f"featnet_jax/weights/{path.name}"
    return str(path)


def read_digests(directory: str | os.PathLike | None = None) -> dict[str, str]:
    """File name -> SHA-256 hex digest of the shipped files, from ``DIRECTORY/SHA256SUMS``
    (default: the package's ``featnet_jax/weights/``); ``{}`` when the folder has none (weights
    of one's own are not checked). Raises CheckpointError for a malformed line."""
    path = Path(DEFAULT_WEIGHTS_DIR if directory is None else directory) / DIGESTS_FILE
    if not path.is_file():
        return {}
    digests = {}
    for number, line in enumerate(path.read_text().splitlines(), 1):
        parts = line.split(maxsplit=1)
        if not parts:
            continue
        if len(parts) != 2 or not re.fullmatch(r"[0-9a-f]{64}", parts[0]):
            raise CheckpointError(f"{display_path(path)}: line {number} is not '<SHA-256 hex "
                                  f"digest>  <file name>' ({line.strip()[:60]!r})")
        digests[parts[1].strip().lstrip("*")] = parts[0]
    return digests


def model_digest(variables: Any, config: FeatNetConfig) -> str:
    """8 hex digits of SHA-256 over ``config`` (every field) and the parameters' bytes: what a
    cache of features records, so that features of other weights (or of the same weights under
    another config, such as another cluster ball) are not reused as these."""
    h = hashlib.sha256(json.dumps(config.to_dict(), sort_keys=True).encode())
    for leaf in jax.tree_util.tree_leaves(variables):
        h.update(np.ascontiguousarray(np.asarray(leaf)).tobytes())
    return h.hexdigest()[:8]


def file_digest(path: Path) -> str:
    """SHA-256 hex digest of the file ``path``."""
    return hashlib.sha256(path.read_bytes()).hexdigest()


def modified_files(name: str, directory: str | os.PathLike | None = None) -> tuple[Path, ...]:
    """The files of the weights ``name`` in ``directory`` (default: the package's
    ``featnet_jax/weights/``) that exist but differ from their digest in its ``SHA256SUMS``:
    ``()`` for shipped weights as shipped, and for weights without a digest (not shipped)."""
    directory = Path(DEFAULT_WEIGHTS_DIR if directory is None else directory)
    digests = read_digests(directory)
    return tuple(directory / f for f in weights_files(name)
                 if f in digests and (directory / f).is_file()
                 and file_digest(directory / f) != digests[f])


def _warn_modified(modified: tuple[Path, ...]) -> None:
    """One line saying which named weights files are not the shipped ones."""
    if modified:
        digests = display_path(modified[0].parent / DIGESTS_FILE)
        warnings.warn(f"{', '.join(display_path(p) for p in modified)}: not the shipped "
                      f"file{'s' if len(modified) > 1 else ''} (SHA-256 differs from {digests}: "
                      "modified, e.g. written over by export_weights); loaded anyway",
                      ModifiedWeightsWarning, stacklevel=4)   # load_named's / load_model's caller


def _read_named(name: str, check: bool, directory: str | os.PathLike | None
                ) -> tuple[dict[str, Any], FeatNetConfig]:
    """:func:`load_named` without comparing the files with their shipped digests."""
    directory = Path(DEFAULT_WEIGHTS_DIR if directory is None else directory)
    weights_path = directory / f"{name}{WEIGHTS_SUFFIX}"
    if NAME_PATTERN.fullmatch(name) and weights_path.is_file():
        # a NAME_config.json missing beside it is reported by load_variables
        return load_variables(weights_path, check=check)
    available = ", ".join(available_weights(directory)) or "none"
    if name == DEFAULT_NAME:
        raise CheckpointError(
            f"{directory}: no pretrained weights shipped ({weights_path.name} missing; "
            f"available: {available}); train a model (python -m experiments.train) and pass "
            "its folder as the weights")
    raise CheckpointError(f"{directory}: no weights named {name!r} (available: {available})")


def _load_named(name: str, check: bool, directory: str | os.PathLike | None
                ) -> tuple[dict[str, Any], FeatNetConfig, tuple[Path, ...]]:
    """:func:`load_named` and the files of those weights that are not the shipped ones
    (:func:`modified_files`, warned about)."""
    variables, config = _read_named(name, check, directory)
    modified = modified_files(name, directory)
    _warn_modified(modified)
    return variables, config, modified


def load_named(name: str, check: bool = True, directory: str | os.PathLike | None = None
               ) -> tuple[dict[str, Any], FeatNetConfig]:
    """The weights called ``name`` (one of :func:`available_weights`) -> ``(variables, config)``.

    Files that differ from the digests shipped beside them (``SHA256SUMS``, see
    :func:`modified_files`) load with a :class:`ModifiedWeightsWarning` naming them.

    Args:
      name: e.g. ``default`` (the shipped product default, :func:`load_default`).
      check: verify that names and shapes fit ``FeatNet(config)``.
      directory: where the named weights lie (default: the package's ``featnet_jax/weights/``).

    Raises:
      CheckpointError: an unknown name (the message lists the available ones), or missing,
        corrupt or mismatched files.
    """
    variables, config, _ = _load_named(name, check, directory)
    return variables, config


def load_default(check: bool = True) -> tuple[dict[str, Any], FeatNetConfig]:
    """The pretrained weights shipped in ``featnet_jax/weights/`` -> ``(variables, config)``:
    ``load_named("default")``."""
    return load_named(DEFAULT_NAME, check=check)


#: How :func:`load_model` describes shipped weights, by name.
SHIPPED_DESCRIPTION = "shipped {name} (featnet_jax/weights)"
#: How :func:`load_model` describes the shipped default weights.
DEFAULT_WEIGHTS_NAME = SHIPPED_DESCRIPTION.format(name=DEFAULT_NAME)
#: How :func:`load_model` describes named weights whose files are not the shipped ones.
MODIFIED_DESCRIPTION = "{name} (featnet_jax/weights), modified: not the shipped files"


def load_model(checkpoint: str | os.PathLike | None = None, weights: str | None = None
               ) -> tuple[dict[str, Any], FeatNetConfig, str]:
    """The weights a command line was given: shipped ones by name (``weights``, one of
    :func:`available_weights`; the ``default`` ones when neither argument is given), or
    ``checkpoint`` (a ``.msgpack`` file, a weights folder or a training workdir of Orbax
    checkpoints, see :func:`load_variables`). At most one of the two may be given.

    Returns ``(variables, config, description)``, the description naming the weights for
    reports (:data:`MODIFIED_DESCRIPTION`, with a :class:`ModifiedWeightsWarning`, for named
    weights whose files differ from their shipped digests). Raises :class:`CheckpointError`
    when both are given, when ``checkpoint`` does not exist or is unusable, or when ``weights``
    names no shipped weights.
    """
    if checkpoint is not None and weights is not None:
        raise CheckpointError(f"both a checkpoint ({os.fspath(checkpoint)}) and shipped weights "
                              f"by name ({weights!r}) given (--checkpoint, --weights): pass one")
    if checkpoint is None:
        name = DEFAULT_NAME if weights is None else weights
        variables, config, modified = _load_named(name, True, None)
        text = MODIFIED_DESCRIPTION if modified else SHIPPED_DESCRIPTION
        return variables, config, text.format(name=name)
    if not os.path.exists(checkpoint):
        raise CheckpointError(f"{checkpoint}: no such checkpoint file or folder (pass a .msgpack "
                              "file, a weights folder or a training workdir)")
    variables, config = load_variables(checkpoint)
    return variables, config, os.fspath(checkpoint)


__all__ = ["save_variables", "load_variables", "load_default", "load_named", "load_model",
           "available_weights", "weights_files", "read_metadata", "check_variables",
           "modified_files", "read_digests", "ModifiedWeightsWarning",
           "DEFAULT_NAME", "WEIGHTS_FILE", "CONFIG_FILE", "DEFAULT_WEIGHTS_DIR"]
