"""[motor] of the lab config is the driver's own configuration, not a copy of it."""
from __future__ import annotations

import dataclasses

from hal.can_motor import CanMotorConfig
from tools.lab_config import MotorSection


def test_motor_section_takes_the_driver_defaults_and_types():
    driver = {f.name: f for f in dataclasses.fields(CanMotorConfig)}
    for f in dataclasses.fields(MotorSection):
        assert f.name in driver, f.name
        assert f.default == driver[f.name].default, f.name
        assert f.type == driver[f.name].type, f.name
    assert MotorSection().motor_config() == CanMotorConfig()
