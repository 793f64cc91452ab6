"""Stage 2: calibration objects and multi-camera DLT calibration."""

from gaptrack.calibration.calibrate import (
    CameraCalibration,
    calibrate_images,
    calibrate_points,
    read_calibration,
    write_calibration,
)
from gaptrack.calibration.dlt import fit_dlt, refine, triangulate_dlt
from gaptrack.calibration.objects import CalibrationObject, load_object

__all__ = [
    "CalibrationObject",
    "CameraCalibration",
    "calibrate_images",
    "calibrate_points",
    "fit_dlt",
    "load_object",
    "read_calibration",
    "refine",
    "triangulate_dlt",
    "write_calibration",
]
