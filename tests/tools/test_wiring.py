"""`tools.wiring`: the backend registry and the one place a robot is wired from the config."""
from __future__ import annotations

import pytest

from hal.interfaces import BallSensor, MotorDriver
from tools import wiring
from tools.cli import command_args
from tools.config import load_config
from tools.lab_config import lab_setup


def test_every_backend_loads_lazily_and_has_a_builder():
    roles = {"motor": MotorDriver, "ball": BallSensor}
    assert set(wiring.BACKENDS) == set(roles) == set(wiring._BUILDERS)
    for role, base in roles.items():
        assert set(wiring.BACKENDS[role]) == set(wiring._BUILDERS[role]), role
        for name in wiring.BACKENDS[role]:
            cls = wiring.load_backend(role, name)
            assert issubclass(cls, base), (role, name, cls)


def test_unknown_names_are_errors_that_list_the_known_ones():
    with pytest.raises(ValueError, match=r"unknown motor backend 'odrive'.*'can'"):
        wiring.load_backend("motor", "odrive")
    with pytest.raises(ValueError, match="unknown backend role 'lidar'"):
        wiring.load_backend("lidar", "x")


@pytest.mark.parametrize("options, in_fleet, parts", [
    (dict(backend="can"), False, wiring.Parts("can", "udp")),
    (dict(backend="can", ball="camera"), False, wiring.Parts("can", "camera")),
    (dict(backend="sim"), False, wiring.Parts("sim", "render", "lockstep", truth=True)),
    (dict(backend="sim", camera="ideal", clock="wall"), False,
     wiring.Parts("sim", "ideal", "paced", truth=True)),
    (dict(backend="sim", clock="wall"), True, wiring.Parts("direct", "direct")),
])
def test_the_options_name_the_parts(options, in_fleet, parts):
    assert wiring.choose_parts(command_args("run", **options), in_fleet) == parts


def _robot(parts, tau0_s=None, **options):
    args = command_args("run", backend="sim", **options)
    cfg = load_config(None)
    lc, table = wiring.law_and_table(args, cfg)
    ctl = wiring.controller(args, cfg, table, lc)
    clock = wiring.make_clock(parts)
    return wiring.build_robot(parts, args, cfg, lab_setup(args, cfg), table, ctl, clock,
                              tau0_s), table


def test_a_lone_simulated_robot_starts_off_the_orbit_by_xi0():
    robot, table = _robot(wiring.Parts("sim", "ideal", "lockstep"), xi0="0.01,0,0")
    try:
        assert type(robot.driver).__name__ == "SimulatedCanMotor"
        assert type(robot.ball).__name__ == "PlantBallSensor"
        x_star = wiring.start_state(table, (0.0, 0.0, 0.0))
        assert robot.plant.x[0] == pytest.approx(x_star[0] + 0.01)
        assert robot.plant.x[1] == 0.0
    finally:
        robot.driver.close()


def test_a_simulated_fleet_member_starts_on_its_orbit_at_its_self_time():
    from sim_hal.orbit import initial_state
    robot, table = _robot(wiring.Parts("direct", "direct"), tau0_s=7.3, clock="wall")
    try:
        assert type(robot.driver).__name__ == "DirectDrive"
        assert type(robot.ball).__name__ == "DirectBallSensor"
        theta0 = initial_state(table, 7.3)[0]
        assert robot.plant.x[1] == pytest.approx(theta0)
    finally:
        robot.driver.close()


def test_direct_parts_are_the_one_simulated_robot_of_run_and_the_fleets():
    """`bfly run`'s sim fleet member (which is also every robot of the process fleet,
    `tools.fleet_runs`) and the lock-step fleet's robots take their drive and ball channel
    from `wiring.direct_parts` (the BACKENDS "direct" entries), with the lab's noise
    constants when asked."""
    import inspect

    from gains.models.butterfly import ButterflyParams
    from hal.interfaces import SimClock
    from sim_hal.ball_sensors import BALL_NOISE_RAD, VELOCITY_NOISE_RAD_S
    from sim_hal.plant import ButterflyPlant
    from tools import fleet_runs, fleet_sim, wiring

    plant = ButterflyPlant(ButterflyParams(), [0.0, 0.0, 0.0, 0.0])
    drive, ball = wiring.direct_parts(plant, SimClock(), camera_rate_hz=100.0, camera_delay_s=0.01,
                                      noise=True, drive_seed=3, ball_seed=4)
    assert type(drive) is wiring.load_backend("motor", "direct")
    assert type(ball) is wiring.load_backend("ball", "direct")
    assert drive.encoder.velocity_noise_rad_s == VELOCITY_NOISE_RAD_S and ball.channel.noise_rad == BALL_NOISE_RAD
    assert ball.period_s == 0.01 and ball.delay_s == 0.01 and ball.drive is drive
    quiet = wiring.direct_parts(plant, SimClock(), camera_rate_hz=60.0)
    assert quiet[0].encoder.velocity_noise_rad_s == 0.0 and quiet[1].channel.noise_rad == 0.0
    for src in (inspect.getsource(fleet_sim), inspect.getsource(wiring._direct_drive)):
        assert "direct_parts(" in src and "DirectDrive(" not in src
    # the process fleet's sim robots are `bfly run --backend sim --clock wall` processes
    assert '"--backend", "sim", "--clock", "wall"' in inspect.getsource(fleet_runs)
