"""The one error type of calibration, so that the command line can tell the user's mistakes from its own bugs."""

from __future__ import annotations


class CalibrationError(ValueError):
    """Calibration cannot go on: the message names the camera, the file or frames, and says what to try."""
