"""Registration of two point clouds, end to end: input -> algorithm -> result.

The stages, each its own small function (paper Sec. 5.3; REFERENCE.md "Inference protocol"):

1. :func:`featnet_jax.preparation.prepare`: a cloud as the network was trained on it
   (:class:`~featnet_jax.preparation.Preparation`: optional range crop, VoxelGrid 0.2 m, seeded
   random subset of at most 16,384 points), moved to a local frame (a per-cloud origin
   subtracted in float64; a tilted cloud levelled, :mod:`featnet_jax.levelling`) and cast to
   float32;
2. :func:`extract_features`: 3DFeat-Net keypoints and descriptors of one cloud
   (:func:`featnet_jax.inference.detect_and_describe`);
3. :func:`estimate`: nearest-descriptor matching and RANSAC
   (:func:`featnet_jax.registration.register_features`), the chance consensus
   (:func:`featnet_jax.registration.registration_null`) and :func:`registration_failure` (too
   few keypoints, no model); with an initial guess (``register(init=...)``) only the matches
   that agree with it (:func:`init_mask`);
4. :func:`featnet_jax.verification.verify`: the checks that see aliasing (the best distinct
   RANSAC mode, the inliers' spread, a short ICP of the dense clouds from RANSAC's estimate);
5. :func:`decide`: the answer (RANSAC's transform, or with ``icp`` the better-fitting of
   RANSAC's and ICP's) and whether it is trusted, by the calibrated rule of
   :mod:`featnet_jax.acceptance` (:func:`~featnet_jax.acceptance.trust_failure`).

:func:`register` runs them in order and returns a :class:`PairRegistration` whose transform is
in the caller's frames (float64); :func:`point_attention` gives the detector's attention of
every point (paper Fig. 5). The command lines ``register``, ``extract`` and ``visualize`` and
the package's one-call API (``featnet_jax.register``) enter the library here.
"""
from __future__ import annotations

import dataclasses
import math
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from featnet_jax.acceptance import (TRUST_STATISTICS, Evidence, TrustEvidence, icp_answer,
                                    calibrated_radius, rejection_reason, rule_for, rule_record,
                                    trust_evidence, trust_failure)
from featnet_jax.compilation_cache import Compilation, watch_compilation
from featnet_jax.config import MIN_KEYPOINTS, FeatNetConfig, RansacConfig
from featnet_jax.features import Features, to_numpy
from featnet_jax.inference import detect, detect_and_describe
from featnet_jax.preparation import Preparation, PreparedCloud, from_local, prepare, to_local
from featnet_jax.refinement import ICP_MAX_DISTANCE, IcpOutcome, IcpResult, icp_refine
from featnet_jax.registration import (RegistrationResult, match_descriptors, register_features,
                                      registration_null)
from featnet_jax.verification import FITNESS_DISTANCE, Verification, verify

#: Default ``init_radius`` of :func:`register`, metres: a putative match is kept when its target
#: keypoint lies this close to the source keypoint mapped by the initial guess.
INIT_RADIUS = 5.0


class Matches(NamedTuple):
    """The putative matches of a registration (valid source keypoints, in row order).

    Attributes:
      src: (C, 3) float32 source keypoints, metres (source frame).
      tgt: (C, 3) float32 target keypoint of each, nearest in descriptor space (target frame).
      inliers: (C,) bool, residual under the RANSAC transform below the inlier threshold.
    """

    src: np.ndarray
    tgt: np.ndarray
    inliers: np.ndarray


class InitialGuess(NamedTuple):
    """The initial guess of a registration (:func:`register`'s ``init``) and what it kept.

    Attributes:
      transform: (4, 4) float64, the guess, source -> target in the caller's frames.
      radius: metres; putative matches whose target keypoint lies farther than this from the
        source keypoint mapped by the guess were dropped before RANSAC.
      kept: putative matches kept.
      total: putative matches before the guess (the valid source keypoints).
    """

    transform: np.ndarray
    radius: float
    kept: int
    total: int

    def note(self) -> str:
        """``"12 of 64 putative matches within 5 m of the initial guess"``."""
        return (f"{self.kept} of {self.total} putative matches within {self.radius:g} m of the "
                "initial guess")


@dataclasses.dataclass(frozen=True)
class PairRegistration:
    """The result of :func:`register`: the source -> target transform and how it was found.

    Attributes:
      transform: (4, 4) float64, maps source points into the target frame, both in the caller's
        frames (ICP's refinement when it was kept).
      success: a usable model (``failure`` is None).
      failure: why registration failed or is not trusted (too few keypoints, no RANSAC model,
        the calibrated rule of :mod:`featnet_jax.acceptance`), or None.
      num_matches: putative matches (valid source keypoints; with ``init`` those it kept).
      num_inliers: RANSAC inliers among them.
      iterations: adaptive RANSAC iteration count.
      null_inliers: the pair's chance consensus (RANSAC on the matches randomly re-paired,
        :func:`featnet_jax.registration.registration_null`).
      features_src, features_tgt: NumPy :class:`Features` of the two clouds (local frames).
      matches: the putative matches and their inliers (:class:`Matches`, local frames).
      src, tgt: the clouds as registered (:class:`PreparedCloud`: local float32 points,
        origins, preparation steps).
      timing_s: seconds per stage: ``prepare``, ``features_src`` and ``features_tgt`` (JIT
        compilation included when it happened: ``compilation``), ``ransac``, ``null`` (the
        chance consensus), and ``icp`` when run.
      config, ransac_config, preparation, seed: the settings used (``preparation``: the
        source's, and the target's unless ``preparation_tgt``).
      transform_ransac: (4, 4) float64, RANSAC's transform (caller's frames).
      icp: with ``icp``, RANSAC's and the dense check's ICP transform scored alike, which was
        kept and why (:func:`decide`), else None.
      verification: the checks of :func:`featnet_jax.verification.verify` (None when
        registration failed before them: too few keypoints, no RANSAC model).
      trust: the :class:`featnet_jax.acceptance.TrustEvidence` of the answer, judged by
        :func:`featnet_jax.acceptance.trust_failure` (None as ``verification``).
      compilation: what XLA did during ``features_src`` and ``features_tgt``
        (:class:`featnet_jax.compilation_cache.Compilation`: programs compiled or read from the
        persistent cache, seconds; ``.status`` ``"compiled"`` / ``"cache"`` / ``"none"``).
      init: the :class:`InitialGuess` when one was given, else None.
    """

    transform: np.ndarray
    success: bool
    failure: str | None
    num_matches: int
    num_inliers: int
    iterations: int
    null_inliers: int
    features_src: Features
    features_tgt: Features
    matches: Matches
    src: PreparedCloud
    tgt: PreparedCloud
    timing_s: dict[str, float]
    config: FeatNetConfig
    ransac_config: RansacConfig
    preparation: Preparation
    seed: int
    transform_ransac: np.ndarray
    icp: IcpOutcome | None = None
    preparation_tgt: Preparation | None = None
    compilation: dict[str, Compilation] = dataclasses.field(default_factory=dict)
    verification: Verification | None = None
    trust: TrustEvidence | None = None
    init: InitialGuess | None = None

    @property
    def points_src(self) -> np.ndarray:
        """(N1, 3) float32 source points as registered, local frame."""
        return self.src.points

    @property
    def points_tgt(self) -> np.ndarray:
        """(N2, 3) float32 target points as registered, local frame."""
        return self.tgt.points

    @property
    def transform_local(self) -> np.ndarray:
        """(4, 4) float64 :attr:`transform` between the local frames (``points_src`` into
        ``points_tgt``)."""
        return to_local(self.transform, self.src.origin, self.tgt.origin, self.src.rotation,
                        self.tgt.rotation)

    @property
    def keypoints_src(self) -> int:
        """Valid keypoints of the source cloud."""
        return int(self.features_src.num_valid)

    @property
    def keypoints_tgt(self) -> int:
        """Valid keypoints of the target cloud."""
        return int(self.features_tgt.num_valid)

    @property
    def evidence(self) -> Evidence:
        """What the success decision was based on."""
        return Evidence(self.num_inliers, self.num_matches, self.iterations,
                        self.ransac_config.max_iterations, self.null_inliers)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-able summary (what ``register --output`` writes): ``success``,
        ``failure_reason``, ``transform`` (4x4 list, caller's frames), keypoint / match /
        inlier counts, ``inlier_ratio``, ``ransac_iterations``, ``ransac_hit_cap``,
        ``ransac_threshold``, ``preparation`` (each step's point count, the origins, each
        cloud's levelling: :meth:`featnet_jax.levelling.Levelling.to_dict`, None when made
        without), ``config`` (the settings; ``target_preparation`` when the target's
        differ), ``ransac`` (its transform), with ICP also ``ransac``'s
        ``fitness`` / ``inlier_rmse`` and ``icp`` (``transform``, ``fitness``,
        ``inlier_rmse``, ``kept``, ``reason``), with ``init`` also ``init`` (``transform``,
        ``radius_m``, ``matches_kept``, ``matches_total``), then ``timing_s``."""
        ev = self.evidence
        out: dict[str, Any] = {
            "success": self.success, "failure_reason": self.failure,
            "transform": np.asarray(self.transform).tolist(),
            "keypoints_src": self.keypoints_src, "keypoints_tgt": self.keypoints_tgt,
            "putative_matches": self.num_matches, "num_inliers": self.num_inliers,
            "inlier_ratio": ev.inlier_ratio, "ransac_iterations": self.iterations,
            "ransac_hit_cap": ev.hit_cap, "ransac_threshold": self.ransac_config.threshold,
            "null_inliers": self.null_inliers, "inlier_excess": ev.inlier_excess,
            "preparation": {
                "src": dict(self.src.steps), "tgt": dict(self.tgt.steps),
                "origin_src": self.src.origin.tolist(), "origin_tgt": self.tgt.origin.tolist(),
                "levelling_src": _levelling_dict(self.src),
                "levelling_tgt": _levelling_dict(self.tgt)},
            "config": {"nms_radius": self.config.nms_radius, "beta": self.config.beta,
                       "max_keypoints": self.config.max_keypoints, "seed": self.seed,
                       "ransac_max_iterations": self.ransac_config.max_iterations,
                       **dataclasses.asdict(self.preparation)},
            "ransac": {"transform": np.asarray(self.transform_ransac).tolist()},
        }
        if self.init is not None:
            out["init"] = {"transform": np.asarray(self.init.transform).tolist(),
                           "radius_m": self.init.radius, "matches_kept": self.init.kept,
                           "matches_total": self.init.total}
        if self.preparation_tgt not in (None, self.preparation):
            out["config"]["target_preparation"] = dataclasses.asdict(self.preparation_tgt)
        if self.icp is not None:
            o = self.icp
            out["ransac"].update(fitness=o.ransac.fitness, inlier_rmse=o.ransac.inlier_rmse)
            out["icp"] = {"transform": from_local(o.icp.transform, self.src.origin,
                                                  self.tgt.origin, self.src.rotation,
                                                  self.tgt.rotation).tolist(),
                          "fitness": o.icp.fitness, "inlier_rmse": o.icp.inlier_rmse,
                          "kept": o.kept, "reason": o.reason}
        if self.trust is not None:
            v = self.verification
            rule = rule_for(self.trust, self.config.nms_radius)
            stats = {n: self.trust.statistic(n) for n in TRUST_STATISTICS}
            out["trust"] = {"answer": self.trust.answer,
                            "statistics": {n: (x if math.isfinite(x) else None)
                                           for n, x in stats.items()},
                            "rule": rule_record(rule),
                            "rule_nms_radius": calibrated_radius(self.config.nms_radius),
                            "viewpoints": [None if c.viewpoint is None
                                           else c.to_caller(c.viewpoint[None])[0].tolist()
                                           for c in (self.src, self.tgt)],
                            "checks": {k: (val if not isinstance(val, float)
                                           or math.isfinite(val) else None)
                                       for k, val in v.to_dict().items() if k != "timing_s"}}
        out["timing_s"] = dict(self.timing_s)
        return out


def _levelling_dict(cloud: PreparedCloud) -> dict[str, Any] | None:
    return None if cloud.levelling is None else cloud.levelling.to_dict()


# ------------------------------------------------------------------------------ stages

def extract_features(variables: Any, points: np.ndarray, config: FeatNetConfig) -> Features:
    """3DFeat-Net keypoints and descriptors of one cloud ``points (N, 3)``, metres.

    Returns NumPy :class:`Features` with ``config.max_keypoints`` rows (computed: blocks).
    """
    return to_numpy(jax.block_until_ready(detect_and_describe(variables, points, config=config)))


def estimate(f_src: Features, f_tgt: Features, ransac_config: RansacConfig, key: jax.Array
             ) -> RegistrationResult:
    """Nearest-descriptor matches of every valid source keypoint and RANSAC on them (paper
    Sec. 5.3: no ratio test, 3-point hypotheses). Returns the computed
    :class:`featnet_jax.registration.RegistrationResult` (``transform`` source -> target)."""
    return jax.block_until_ready(register_features(f_src, f_tgt, key, ransac_config))


def matched_keypoints(f_src: Features, f_tgt: Features, result: RegistrationResult,
                      transform: np.ndarray, threshold: float) -> Matches:
    """The putative matches of ``result`` and their inliers under ``transform (4, 4)`` (residual
    below ``threshold`` metres)."""
    m = np.asarray(f_src.mask, bool)
    a = f_src.keypoints[m]
    b = f_tgt.keypoints[np.asarray(result.tgt_idx)[m]]
    resid = np.linalg.norm(a @ transform[:3, :3].T + transform[:3, 3] - b, axis=1)
    return Matches(a, b, resid < threshold)


def init_mask(f_src: Features, f_tgt: Features, T_init: np.ndarray, radius: float
              ) -> np.ndarray:
    """Which valid source keypoints' putative matches agree with an initial guess ``T_init``
    (4, 4), source -> target in the features' (local) frames: the nearest-descriptor target
    keypoint (as :func:`featnet_jax.registration.register_features` matches) lies within
    ``radius`` metres of the source keypoint mapped by ``T_init``. Returns ``(M_src,)`` bool,
    False on padding rows: ``f_src._replace(mask=...)`` restricts RANSAC to them."""
    tgt_idx, _ = match_descriptors(f_src.descriptors, f_tgt.descriptors, f_tgt.mask)
    T = np.asarray(T_init, np.float64)
    a = np.asarray(f_src.keypoints, np.float64) @ T[:3, :3].T + T[:3, 3]
    b = np.asarray(f_tgt.keypoints, np.float64)[np.asarray(tgt_idx)]
    near = np.linalg.norm(a - b, axis=1) < radius
    return np.asarray(f_src.mask, bool) & near & bool(np.any(f_tgt.mask))


def registration_failure(f_src: Features, f_tgt: Features, result: RegistrationResult,
                         null_inliers: int,
                         max_iterations: int = RansacConfig.max_iterations,
                         check: bool = True) -> str | None:
    """Why ``result`` is not a usable registration (too few keypoints, no RANSAC model, or, with
    ``check``, inliers below the count-only rule of
    :func:`featnet_jax.acceptance.rejection_reason`; ``null_inliers``: the pair's chance
    consensus, :func:`featnet_jax.registration.registration_null`; ``max_iterations``: RANSAC's
    cap), as a message for the user, or None. :func:`register` passes ``check=False`` and
    judges a usable result by the trust rule (:func:`featnet_jax.acceptance.trust_failure`)."""
    k_src, k_tgt = int(f_src.num_valid), int(f_tgt.num_valid)
    if min(k_src, k_tgt) < MIN_KEYPOINTS:
        return (f"too few keypoints (source {k_src}, target {k_tgt}; RANSAC needs at least "
                f"{MIN_KEYPOINTS}): check the clouds, or lower --beta / --nms_radius")
    if not bool(result.success):
        return (f"RANSAC found no model ({int(result.num_inliers)} inliers among "
                f"{int(result.num_matches)} matches): the clouds may not overlap")
    if not check:
        return None
    return rejection_reason(Evidence(int(result.num_inliers), int(result.num_matches),
                                     int(result.iterations), max_iterations, null_inliers))


def decide(verification: Verification, num_inliers: int, num_matches: int, null_inliers: int,
           T_ransac: np.ndarray, icp: bool) -> tuple[np.ndarray, IcpOutcome | None,
                                                      TrustEvidence]:
    """The answer and its evidence: RANSAC's transform, or with ``icp`` the one
    :func:`featnet_jax.acceptance.icp_answer` picks between RANSAC's and the dense check's ICP
    (both scored alike; however far ICP moved, the trust rule then judges the answer kept).
    Returns ``(T (4, 4) local frames, IcpOutcome or None without icp, TrustEvidence)``."""
    v = verification
    answer = icp_answer(v.fitness_ransac, v.fitness_icp) if icp else "ransac"
    trust = trust_evidence(num_inliers, num_matches, null_inliers, v, answer)
    if not icp:
        return T_ransac, None, trust
    before = IcpResult(np.asarray(T_ransac, np.float64), v.fitness_ransac, v.rmse_ransac)
    after = IcpResult(v.icp_transform, v.fitness_icp, v.rmse_icp)
    moved = f"moved {v.icp_shift_m:.2f} m, {v.icp_shift_deg:.2f} deg"
    if answer == "icp":
        reason = (f"ICP fitness {v.fitness_icp:.3f} >= RANSAC's {v.fitness_ransac:.3f}, {moved} "
                  f"({v.icp_inliers} keypoint matches agree with it): ICP's transform kept")
    else:
        reason = (f"ICP fitness {v.fitness_icp:.3f} below RANSAC's {v.fitness_ransac:.3f}: "
                  "RANSAC's transform kept")
    return (after.transform if answer == "icp" else before.transform,
            IcpOutcome(before, after, answer == "icp", reason), trust)


# ------------------------------------------------------------------------------ the pipeline

def _checked_init(init: np.ndarray | None, init_radius: float) -> np.ndarray | None:
    """``init`` as a (4, 4) float64 array (None stays None); ``ValueError`` for a non-finite or
    misshapen guess or a radius that is not > 0."""
    if init is None:
        return None
    init = np.array(init, np.float64)
    if init.shape != (4, 4) or not np.isfinite(init).all():
        raise ValueError(f"init: expected a finite (4, 4) transform, got shape {init.shape}")
    if not init_radius > 0:
        raise ValueError(f"init_radius: expected > 0 metres, got {init_radius}")
    return init


def register(src: np.ndarray, tgt: np.ndarray, variables: Any, config: FeatNetConfig,
             ransac_config: RansacConfig = RansacConfig(), seed: int = 0, icp: bool = False,
             icp_distance: float = ICP_MAX_DISTANCE, preparation: Preparation = Preparation(),
             preparation_tgt: Preparation | None = None, init: np.ndarray | None = None,
             init_radius: float = INIT_RADIUS) -> PairRegistration:
    """Register ``src`` into ``tgt``'s frame with 3DFeat-Net keypoints, descriptors and RANSAC.

    Args:
      src, tgt: (N1, 3), (N2, 3) float64 (or float32) points, metres, each in its own frame
        (raw scans, georeferenced clouds: :func:`~featnet_jax.preparation.prepare` makes them like
        the training clouds).
      variables, config: the network (e.g. :func:`featnet_jax.pretrained.load_default`).
      ransac_config: RANSAC settings (paper: 1 m inlier threshold, at most 10,000 iterations).
      seed: seeds RANSAC (``jax.random.PRNGKey(seed)``) and the random subsets (one generator,
        source first).
      icp: answer with the dense check's point-to-plane ICP from RANSAC's estimate when it
        fits the dense clouds at least as well as RANSAC's (:func:`decide`; further refined
        with correspondences within ``icp_distance`` metres when that is not the check's 1 m);
        the trust rule judges whichever answer is kept.
      preparation: :class:`Preparation` (default: VoxelGrid 0.2 m, at most 16,384 points, a
        cloud tilted by 5 deg or more levelled: ``level="auto"``); each cloud is levelled on
        its own, and the transform composed back into the caller's frames,
        ``T = A_tgt^-1 . T_levelled . A_src`` (:func:`~featnet_jax.preparation.from_local`).
      preparation_tgt: the target's, when it differs (e.g. its own ``gravity``); None: the same.
      init: (4, 4) an initial guess of the source -> target transform in the caller's frames,
        or None. With one, RANSAC (and the chance consensus and checks after it) sees only the
        putative matches whose target keypoint lies within ``init_radius`` metres of the
        source keypoint mapped by the guess (:func:`init_mask`, in the local frames:
        :func:`~featnet_jax.preparation.to_local`); ICP then starts from RANSAC's estimate on
        them, and the trust rule judges the result as without a guess. A guess that keeps
        fewer than 3 matches gives "RANSAC found no model".
      init_radius: metres (default :data:`INIT_RADIUS` 5 m), > 0.
    Returns:
      :class:`PairRegistration` (transform in the caller's frames, float64); a failure or an
      untrusted result is reported in it (``success`` False, ``failure``), not raised.
    """
    init = _checked_init(init, init_radius)
    timing = {}
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    p_src = prepare(src, rng, preparation, "source")
    p_tgt = prepare(tgt, rng, preparation if preparation_tgt is None else preparation_tgt,
                    "target")
    t1 = time.perf_counter()
    with watch_compilation() as c_src:
        f_src = extract_features(variables, p_src.points, config)
    t2 = time.perf_counter()
    with watch_compilation() as c_tgt:
        f_tgt = extract_features(variables, p_tgt.points, config)
    t3 = time.perf_counter()
    timing["prepare"], timing["features_src"], timing["features_tgt"] = t1 - t0, t2 - t1, t3 - t2
    return register_described(
        Described(p_src, f_src), Described(p_tgt, f_tgt), config, ransac_config, seed, icp,
        icp_distance, preparation, preparation_tgt, init, init_radius, timing,
        {"features_src": c_src, "features_tgt": c_tgt})


class Described(NamedTuple):
    """A cloud as prepared (:func:`featnet_jax.preparation.prepare`) and its features
    (:func:`extract_features`): what :func:`register_described` registers, e.g. from a cache
    of a drive's scans (``featnet_jax.loop_closure``).

    Attributes:
      cloud: :class:`~featnet_jax.preparation.PreparedCloud` (local float32 points, origin,
        levelling).
      features: NumPy :class:`Features` of ``cloud.points`` (local frame).
    """

    cloud: PreparedCloud
    features: Features


def describe(points: np.ndarray, variables: Any, config: FeatNetConfig,
             preparation: Preparation = Preparation(), rng: np.random.Generator | None = None,
             name: str = "cloud") -> Described:
    """Prepare ``points (N, 3)`` (metres, the caller's frame) and extract its features: the
    per-cloud half of :func:`register`. ``rng`` draws the random subset (None: seed 0);
    ``name`` names the cloud in errors."""
    rng = np.random.default_rng(0) if rng is None else rng
    cloud = prepare(points, rng, preparation, name)
    return Described(cloud, extract_features(variables, cloud.points, config))


def register_described(src: Described, tgt: Described, config: FeatNetConfig,
                       ransac_config: RansacConfig = RansacConfig(), seed: int = 0,
                       icp: bool = False, icp_distance: float = ICP_MAX_DISTANCE,
                       preparation: Preparation = Preparation(),
                       preparation_tgt: Preparation | None = None,
                       init: np.ndarray | None = None, init_radius: float = INIT_RADIUS,
                       timing: dict[str, float] | None = None,
                       compilation: dict[str, Compilation] | None = None) -> PairRegistration:
    """The per-pair half of :func:`register` (stages 3-5: matching and RANSAC, the checks, the
    answer and the trust rule) on two :class:`Described` clouds; the arguments as
    :func:`register`'s (``preparation`` / ``preparation_tgt`` and ``config`` recorded in the
    result; ``timing``: seconds of the stages already run). The same result as :func:`register`
    for the same clouds, features and seed."""
    init = _checked_init(init, init_radius)
    timing = dict(timing or {})
    p_src, f_src, p_tgt, f_tgt = src.cloud, src.features, tgt.cloud, tgt.features
    t3 = time.perf_counter()
    frames = (p_src.origin, p_tgt.origin, p_src.rotation, p_tgt.rotation)
    f_match, guess = f_src, None          # f_match: the source keypoints RANSAC may match
    if init is not None:
        keep = init_mask(f_src, f_tgt, to_local(init, *frames), init_radius)
        guess = InitialGuess(init, float(init_radius), int(keep.sum()), int(f_src.num_valid))
        f_match = f_src._replace(mask=keep, num_valid=np.asarray(guess.kept, np.int32))
    key = jax.random.PRNGKey(seed)
    res = estimate(f_match, f_tgt, ransac_config, key)
    t_null = time.perf_counter()
    timing["ransac"] = t_null - t3
    null = int(registration_null(f_match, f_tgt, res, key, ransac_config))
    timing["null"] = time.perf_counter() - t_null
    T_ransac = np.asarray(res.transform, np.float64)
    failure = registration_failure(f_src, f_tgt, res, null, ransac_config.max_iterations,
                                   check=False)
    T_local, outcome, verification, trust = T_ransac, None, None, None
    if failure is None:
        verification = verify(f_match, f_tgt, np.asarray(res.tgt_idx), T_ransac, p_src.points,
                              p_tgt.points, key, ransac_config,
                              viewpoints=(p_src.viewpoint, p_tgt.viewpoint))
        timing.update(verification.timing_s)
        T_local, outcome, trust = decide(verification, int(res.num_inliers),
                                         int(res.num_matches), null, T_ransac, icp)
        if icp and outcome.kept and icp_distance != FITNESS_DISTANCE:
            t4 = time.perf_counter()
            T_local = icp_refine(p_src.points, p_tgt.points, T_local, icp_distance).transform
            timing["icp"] = time.perf_counter() - t4
        failure = trust_failure(trust, nms_radius=config.nms_radius)
    if failure is not None and guess is not None:
        failure = f"{failure} ({guess.note()})"
    matches = matched_keypoints(f_match, f_tgt, res, T_local, ransac_config.threshold)
    return PairRegistration(
        transform=from_local(T_local, *frames),
        success=failure is None, failure=failure, num_matches=int(res.num_matches),
        num_inliers=int(res.num_inliers), iterations=int(res.iterations), null_inliers=null,
        features_src=f_src, features_tgt=f_tgt, matches=matches, src=p_src, tgt=p_tgt,
        timing_s=timing, config=config, ransac_config=ransac_config, preparation=preparation,
        seed=seed, transform_ransac=from_local(T_ransac, *frames), icp=outcome,
        preparation_tgt=preparation_tgt, compilation=dict(compilation or {}),
        verification=verification, trust=trust, init=guess)


def point_attention(variables: Any, points: np.ndarray, config: FeatNetConfig) -> np.ndarray:
    """Detector attention with every point of ``points (N, 3)`` as a cluster centre (no NMS):
    ``(N,)`` float32, >= 0 (paper Fig. 5)."""
    attention, _ = detect(variables, jnp.asarray(points), config=config)
    return np.asarray(attention, np.float32)
