"""Camera calibration: intrinsics (checkerboard / ChArUco) and AprilTag-board extrinsics, and the calibration file."""

from .camera import CalibrationError, Camera, load_calibration, save_calibration, select_cameras

__all__ = ["CalibrationError", "Camera", "load_calibration", "save_calibration", "select_cameras"]
