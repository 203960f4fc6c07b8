"""Calibration tools (`swabd calibrate reference|force|grip`), docs/calibration.md."""
