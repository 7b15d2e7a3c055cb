"""Sensor calibration as MotionCal / x-IMU3 / Fusion users expect it, as pure library code.

Why here: a GUI wizard drives the streaming helpers and the source edge applies the saved result, so the
algorithms, their gates and the file format live in one place without any GUI.

* :class:`GyroBiasEstimator`: gyro bias as the mean over a still window (default 3 s) that restarts
  when the user moves.
* :class:`AccelSixPosition` and :func:`fit_accel_linear`: accelerometer bias/scale from the six faces,
  or the full linear model from ≥ 9 static orientations.
* :func:`ellipsoid_fit` (Li & Griffiths 2004), :func:`fit_mag` (with MotionCal's acceptance gates) and
  the streaming :class:`MagCalibrator`: magnetometer hard + soft iron, coverage of 100 equal-area
  sphere regions (:func:`sphere_regions`), fit error and field strength.
* :class:`SensorCalibration`: one JSON file per sensor that carries the formulas it was made for
  (:data:`MODEL`), because the tools disagree on conventions (Fusion ``S (u - h)``, the x-IMU3 manual
  ``S u - h``, MotionCal ``invW (m - V)``); a file written for another formula is refused on load.

Units are the canonical ones of :class:`~agof_viz.core.MargSample`: rad/s, m/s² (specific
force, +g on the up axis at rest), µT, seconds.

One module per concern: :mod:`.still` (the stillness test), :mod:`.gyro`, :mod:`.accel`, :mod:`.mag`
(with :mod:`.coverage`, the sphere regions) and :mod:`.files`; the shared error type in :mod:`.base`.
Everything public is re-exported here.
"""

from __future__ import annotations

from agof_viz.calibration.accel import (
    AccelPoseProgress,
    AccelSixPosition,
    AccelSixResult,
    face_of,
    fit_accel_linear,
)
from agof_viz.calibration.base import STANDARD_GRAVITY, CalibrationError
from agof_viz.calibration.coverage import N_REGIONS, coverage_pct, gaps_pct, region_counts, sphere_regions
from agof_viz.calibration.files import (
    FILE_FORMAT,
    FILE_VERSION,
    MODEL,
    SensorCalibration,
    calibration_file_name,
    load_calibrations,
)
from agof_viz.calibration.gyro import GyroBiasEstimator, GyroBiasProgress
from agof_viz.calibration.mag import (
    MOTIONCAL_FIELD_RANGE,
    EllipsoidFit,
    MagCalibrator,
    MagFit,
    MagFitStatus,
    MagGates,
    apply_mag_model,
    ellipsoid_fit,
    fit_mag,
)

__all__ = [
    "FILE_FORMAT", "FILE_VERSION", "MODEL", "MOTIONCAL_FIELD_RANGE", "N_REGIONS", "STANDARD_GRAVITY",
    "AccelPoseProgress", "AccelSixPosition", "AccelSixResult", "CalibrationError", "EllipsoidFit",
    "GyroBiasEstimator", "GyroBiasProgress", "MagCalibrator", "MagFit", "MagFitStatus", "MagGates",
    "SensorCalibration", "apply_mag_model", "calibration_file_name", "coverage_pct", "ellipsoid_fit",
    "face_of", "fit_accel_linear", "fit_mag", "gaps_pct", "load_calibrations", "region_counts",
    "sphere_regions",
]
