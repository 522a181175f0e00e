"""The hardware abstraction: interfaces (`hal.interfaces`) and real backends.

Importing `hal` is cheap: backends (python-can, OpenCV) load only when chosen (the wiring
of a robot, `tools.wiring.BACKENDS`, imports the one its config names).
"""
from hal.interfaces import (BallSample, BallSensor, Clock, DriveFault, DriveStatus,
                            EncoderSample, HalError, HalTimeout, MonotonicClock,
                            MotorDriver, SimClock)

__all__ = ["BallSample", "BallSensor", "Clock", "DriveFault", "DriveStatus",
           "EncoderSample", "HalError", "HalTimeout", "MonotonicClock", "MotorDriver",
           "SimClock"]
