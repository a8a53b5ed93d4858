"""Camera devices: the camera model and calibration file, the capture bundle."""
