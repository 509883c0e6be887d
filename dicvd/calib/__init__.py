"""Camera and stereo-rig calibration (thesis chapter 3) on OpenCV.

A campaign calibrates its rig once from target images; every run reuses the result.

- :mod:`~dicvd.calib.targets`: target specs, object points, detection (chessboard, circle grids)
- :mod:`~dicvd.calib.mono`: single-camera calibration -> :class:`Calibration`
- :mod:`~dicvd.calib.stereo`: stereo calibration + rectification -> :class:`StereoCalibration`
- :mod:`~dicvd.calib.report`: reprojection errors, outlier views, coverage, epipolar error, plots
- :mod:`~dicvd.calib.undistort`: undistortion/rectification maps for frame stacks, point undistortion
- :mod:`~dicvd.calib.io`: YAML/JSON in OpenCV's key layout; OpenCV FileStorage files

Example
-------
>>> from dicvd.calib import TargetSpec, calibrate_stereo_images, save_calibration   # doctest: +SKIP
>>> st = calibrate_stereo_images(left_paths, right_paths, TargetSpec("chessboard", 9, 6, 25.0))  # doctest: +SKIP
>>> save_calibration(st, "calibration.yaml")                                        # doctest: +SKIP
"""
from dicvd.calib.io import (load_calibration, load_opencv_extrinsics, load_opencv_intrinsics, load_opencv_stereo,
                            read_opencv_matrices, save_calibration, save_opencv_filestorage)
from dicvd.calib.mono import Calibration, MonoParams, calibrate_mono, calibrate_mono_images
from dicvd.calib.report import (coverage, epipolar_errors, flag_outlier_views, plot_coverage, plot_view_errors,
                                quality_report, stereo_quality_report)
from dicvd.calib.stereo import StereoCalibration, StereoParams, calibrate_stereo, calibrate_stereo_images
from dicvd.calib.targets import Detection, DetectionParams, TargetSpec, detect_target, detect_targets, object_points
from dicvd.calib.undistort import (UndistortMaps, rectification_maps, remap_stack, undistort_maps,
                                   undistort_points)

__all__ = [
    "TargetSpec", "DetectionParams", "Detection", "object_points", "detect_target", "detect_targets",
    "MonoParams", "Calibration", "calibrate_mono", "calibrate_mono_images",
    "StereoParams", "StereoCalibration", "calibrate_stereo", "calibrate_stereo_images",
    "flag_outlier_views", "coverage", "epipolar_errors", "quality_report", "stereo_quality_report",
    "plot_view_errors", "plot_coverage",
    "UndistortMaps", "undistort_maps", "rectification_maps", "remap_stack", "undistort_points",
    "save_calibration", "load_calibration", "load_opencv_intrinsics", "load_opencv_extrinsics",
    "load_opencv_stereo", "read_opencv_matrices", "save_opencv_filestorage",
]
