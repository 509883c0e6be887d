"""Side-slip angle and vehicle motion from a ground-facing camera or stereo rig (thesis chapter 5).

Two steps with a table between them, so the estimate can be rerun without re-tracking:

>>> from dicvd.sideslip import track_run, estimate_from_tracks          # doctest: +SKIP
>>> intervals, tracks = track_run(frames, t_s, calibration, TrackParams(), SamplingParams())  # doctest: +SKIP
>>> samples = estimate_from_tracks("planar", intervals, tracks, calibration, mount, PlanarParams())  # doctest: +SKIP

``estimate_planar`` / ``estimate_pose`` / ``estimate_stereo`` do both in one call.
"""

from dicvd.sideslip.compare import CompareParams, compare
from dicvd.sideslip.ground import assess_ground
from dicvd.sideslip.estimate import METHODS, PARAMS, estimate_from_tracks, method_params, tracking_params
from dicvd.sideslip.planar import PlanarParams, estimate_planar
from dicvd.sideslip.pose import PoseParams, estimate_pose
from dicvd.sideslip.stereo import StereoParams, estimate_stereo
from dicvd.sideslip.track import SamplingParams, TrackParams, track_run
from dicvd.sideslip.vehicle import COLUMN_DOCS, Mount, apply_offset, calibrate_offset

__all__ = ["METHODS", "PARAMS", "TrackParams", "SamplingParams", "PlanarParams", "PoseParams", "StereoParams",
           "track_run", "estimate_from_tracks", "method_params", "tracking_params", "estimate_planar",
           "estimate_pose", "estimate_stereo", "Mount", "apply_offset", "calibrate_offset", "compare",
           "CompareParams", "assess_ground", "COLUMN_DOCS"]
