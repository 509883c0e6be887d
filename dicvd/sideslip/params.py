"""Plain-value construction and checked ranges of the side-slip parameter dataclasses.

Every parameter dataclass of :mod:`dicvd.sideslip` calls :func:`coerce_fields` in its
``__post_init__``, so it can be built from the plain values a command line or a YAML/JSON
manifest gives (``--set estimate.threshold_px=0.8`` arrives as the string ``"0.8"`` or the
int ``1``): each field is converted to the type of its default (float, int, bool, str), nested
parameter dataclasses (``track``, ``sampling``) accept a mapping of their fields, and every
field is checked against its rule in :data:`RULES`; a value that cannot be converted or is out
of range raises :class:`~dicvd.params.ParamError` (a DicvdError) naming the field. The mechanism
is :func:`dicvd.params.coerce_fields`, the one every stage's parameters use; the rules of these
classes live in this table rather than beside each field so the estimator modules stay readable.

Example
-------
>>> from dicvd.sideslip.track import TrackParams
>>> TrackParams(max_features="100", min_features=50.0).max_features
100
>>> TrackParams(win_size_px=0)
Traceback (most recent call last):
...
dicvd.params.ParamError: TrackParams.win_size_px: must be an odd integer >= 5, got 0 (valid: an odd integer in [5, 201])
"""

from __future__ import annotations

from dicvd.params import Rule as R
from dicvd.params import coerce_fields as _coerce_fields

__all__ = ["RULES", "coerce_fields"]

_COUNT = R(ge=1, le=100_000)            # features, tracks, inliers, keypoints
_SEED = R(ge=0, le=2**32 - 1)
_ANGLE = R(gt=0, le=180)
_REL_TOL = R(gt=0, le=10)               # relative tolerances (0.3 = 30 %)
_PX = R(gt=0, le=1000)
_LEVELS = R(ge=0, le=10)                # image pyramid levels
_FRACTION = R(ge=0, le=1)
_FLAG = R()                             # booleans: true or false, nothing to bound

#: {class name: {field: Rule}}; tests/test_params.py checks every field of every class has one
RULES: dict[str, dict[str, R]] = {
    "TrackParams": {
        "max_features": _COUNT, "min_features": _COUNT, "detector": R(choices=("fast", "gftt")),
        "fast_threshold": R(ge=1, le=255), "gftt_quality": R(gt=0, le=1), "min_distance_px": R(ge=0, le=1000),
        "border_px": R(ge=0, le=1000), "win_size_px": R(ge=5, le=201, odd=True), "max_level": _LEVELS,
        "max_level_cold": _LEVELS, "retry_fraction": _FRACTION, "lk_iters": R(ge=1, le=1000),
        "lk_eps": R(gt=0, le=10), "max_lk_error": R(gt=0, le=65535), "lk_error_factor": R(gt=0, le=1000),
        "forward_backward": _FLAG, "fb_max_px": R(gt=0, le=100), "min_tracks": _COUNT, "sift_fallback": _FLAG,
        "sift_features": _COUNT, "sift_ratio": R(gt=0, le=1), "sift_downscale": R(ge=1, le=16),
        "consistency": _FLAG, "consistency_angle_deg": _ANGLE, "consistency_magnitude_tol": _REL_TOL,
        "consistency_min_px": R(ge=0, le=100), "stereo_win_size_px": R(ge=5, le=201, odd=True, or_zero=True),
        "stereo_max_level": _LEVELS, "stereo_epipolar_max_px": R(gt=0, le=100),
        "stereo_err_factor": R(gt=0, le=100), "stereo_err_quantile": R(gt=0, le=1),
        "stereo_err_min_n": _COUNT, "stereo_carry_mm": R(ge=0, le=1000), "stereo_refine_iters": R(ge=0, le=100),
        "stereo_level0_px": R(ge=0, le=100),
        "cold_shift_guess": _FLAG,
    },
    "SamplingParams": {
        "min_motion_px": R(gt=0, le=10_000), "max_hold_s": R(gt=0, le=3600), "predict": _FLAG,
        "skip_margin": _FRACTION, "max_skip_s": R(ge=0, le=3600), "min_contrast_dn": R(ge=0, le=65535),
        "max_anisotropy": _FRACTION,
    },
    "PlanarParams": {
        "angle_tol_deg": _ANGLE, "magnitude_tol": _REL_TOL, "min_px_tol": R(ge=0, le=100),
        "n_hypotheses": R(ge=1, le=1_000_000), "min_inliers": _COUNT, "seed": _SEED, "track": R(), "sampling": R(),
        "yaw_window_s": R(ge=0, le=60), "outliers": R(),
    },
    "PoseParams": {
        "method": R(choices=("magsac", "usac", "usac_accurate", "ransac", "lmeds")),
        "threshold_px": R(gt=0, le=100), "prob": R(gt=0, lt=1), "max_iters": R(ge=1, le=1_000_000),
        "prefilter": _FLAG, "prefilter_angle_deg": _ANGLE, "prefilter_magnitude_tol": _REL_TOL,
        "min_inliers": R(ge=5, le=100_000), "max_depth": R(gt=0, le=1e9), "lever_arm": _FLAG,
        "max_normal_deg": R(ge=0, le=90), "seed": _SEED, "track": R(), "sampling": R(),
        "rate_window_s": R(ge=0, le=60), "outliers": R(),
    },
    "StereoParams": {
        "threshold_mm": R(gt=0, le=1000), "n_hypotheses": R(ge=1, le=1_000_000), "refine_iters": R(ge=0, le=100),
        "min_inliers": R(ge=3, le=100_000), "robust_mm": R(ge=0, le=1000), "rate_window_s": R(ge=0, le=60),
        "seed": _SEED, "track": R(), "sampling": R(),
        "outliers": R(),
    },
    "CompareParams": {
        "estimate_lag": _FLAG, "max_lag_s": R(gt=0, le=10), "correvit_lag_s": R(ge=-10, le=10),
        "ins_lag_s": R(ge=-10, le=10),
        "min_lag_corr": R(gt=0, le=1),
    },
}


def coerce_fields(obj) -> None:
    """Convert the fields of the frozen dataclass ``obj`` in place to the types of their defaults
    and check them against :data:`RULES` (see :func:`dicvd.params.coerce_fields`)."""
    _coerce_fields(obj, RULES.get(type(obj).__name__))
