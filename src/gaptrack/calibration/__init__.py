"""Stage 2: calibration objects and multi-camera DLT calibration."""

from gaptrack.calibration.objects import CalibrationObject, TagPlacement, load_object

__all__ = ["CalibrationObject", "TagPlacement", "load_object"]
