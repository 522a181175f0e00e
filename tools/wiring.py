"""Wiring a robot from the config: the one place every command that builds one consults.

    options + config -> `choose_parts` -> `Parts` (backend names: motor, ball, clock)
                     -> `build_robot` -> `Robot` (driver, ball sensor, plant or None)

Backends are chosen by name from `BACKENDS` (python-can's `BACKENDS` style: role -> name ->
(module, class)), their module imported only when chosen (`load_backend`), so a rig without
OpenCV can still drive a motor, and a missing dependency is named. The control code (the
loop, the controller) gets a `MotorDriver` and a `BallSensor` and cannot tell which: the
simulator sits behind the same HAL at the lowest layer. A simulated part asks for the plant
(`_Build.plant`), which is made once, on first use.

Used by `bfly run` (all backends), `bfly check` (its ball sensors), `bfly bench` (the
lock-step robot) and `bfly sim-robot` (the plant's start state).
"""
from __future__ import annotations

import importlib
import math
import sys
from dataclasses import dataclass

from gains.config_validation import ConfigError
from hal.interfaces import BackendUnavailable
from tools.common import floats

TWO_PI = 2.0 * math.pi

#: role -> name -> (module, class name); the module is imported when the name is chosen
BACKENDS: dict[str, dict[str, tuple[str, str]]] = {
    "motor": {
        "can": ("hal.can_motor", "CanMotorDriver"),             # the rig: ODrive over CAN
        "sim": ("sim_hal.sim_can_motor", "SimulatedCanMotor"),  # the CAN driver, simulated drive
        "direct": ("sim_hal.direct_drive", "DirectDrive"),      # the plant, no bus (real time)
        "servo": ("hal.servo_motor", "ServoMotorDriver"),       # the paper's rig: TCP servo box
    },
    "ball": {
        "camera": ("vision.capture", "CameraBallSensor"),       # the rig's camera + tracker
        "udp": ("sim_hal.ball_sensors", "UdpBallSensor"),       # a `bfly sim-robot`'s ball
        "render": ("sim_hal.camera", "SimCameraSensor"),        # rendered images + tracker
        "ideal": ("sim_hal.ball_sensors", "PlantBallSensor"),   # the plant's varphi, delayed
        "direct": ("sim_hal.direct_drive", "DirectBallSensor"),  # a DirectDrive's varphi
        "tracker": ("hal.tracker_ball", "TrackerBallSensor"),   # the paper's rig's TCP tracker
    },
}


def register(role: str, name: str, module: str, cls: str) -> None:
    """Add a backend (plug-ins, tests); it needs a builder in `_BUILDERS` to be wired."""
    BACKENDS.setdefault(role, {})[name] = (module, cls)


def load_backend(role: str, name: str):
    """The backend class for `role`/`name`, importing its module now.

    ValueError for an unknown role or name (listing the known ones); BackendUnavailable
    (an ImportError) naming the missing package when its dependency is absent.
    """
    table = BACKENDS.get(role)
    if table is None:
        raise ValueError(f"unknown backend role {role!r}; known: {sorted(BACKENDS)}")
    if name not in table:
        raise ValueError(f"unknown {role} backend {name!r}; known: {sorted(table)}")
    module, cls = table[name]
    try:
        mod = importlib.import_module(module)
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise BackendUnavailable(
            f"{role} backend {name!r} needs {exc.name!r}: pip install {exc.name}") from exc
    return getattr(mod, cls)


@dataclass(frozen=True)
class Parts:
    """A robot as backend names. motor / ball: keys of BACKENDS["motor"] / ["ball"];
    clock: "monotonic" (wall), "lockstep" (SimClock, as fast as it goes), "paced"
    (the simulated clock paced to the wall clock) or "box" (the wall clock, ticks paced by
    the servo box's state packets, `hal.servo_motor.BoxPacedClock`); truth: record the plant's ground truth
    (`firmware_py.truth.TruthLog`, a lone simulated robot)."""

    motor: str
    ball: str
    clock: str = "monotonic"
    truth: bool = False


def choose_parts(args, in_fleet: bool, lab=None) -> Parts:
    """`bfly run`'s options as backend names. --backend can: motor "can", ball --ball (udp
    by default). --backend servo: motor "servo", ball --ball (tracker by default), the
    clock paced by the box unless [servo] pacing (`lab`) is "clock". --backend sim alone:
    the real CAN driver over a virtual bus to the simulated drive ("sim"), ball --camera
    (render or ideal), lock-step clock (--clock wall: paced). --backend sim in a fleet
    (real time, as its peers): "direct" parts."""
    if args.backend == "can":
        return Parts("can", args.ball or "udp")
    if args.backend == "servo":
        pacing = lab.servo.pacing if lab is not None else "box"
        return Parts("servo", args.ball or "tracker", "box" if pacing == "box" else "monotonic")
    if in_fleet:
        return Parts("direct", "direct")
    return Parts("sim", args.camera or "render", "paced" if args.clock == "wall" else "lockstep",
                 truth=True)


def make_clock(parts: Parts):
    """The loop's clock for these parts."""
    from hal.interfaces import MonotonicClock, SimClock
    if parts.clock == "lockstep":
        return SimClock()
    if parts.clock == "paced":
        from sim_hal.paced_clock import PacedSimClock
        return PacedSimClock()
    if parts.clock == "box":
        from hal.servo_motor import BoxPacedClock
        return BoxPacedClock()
    return MonotonicClock()


@dataclass(frozen=True)
class Robot:
    """The built parts: driver (MotorDriver), ball (BallSensor), plant (simulated parts'
    plant, None on the rig)."""

    driver: object
    ball: object
    plant: object | None


# the plant a simulated part drives -------------------------------------------------------
def start_state(table, xi0) -> list[float]:
    """x0 = x*(0) + (xi1, 0, xi2, xi3): the frame at phase 0 off the orbit by xi0
    (`bfly run --backend sim`; `sim_hal.orbit.off_orbit_state` at self-time 0)."""
    from sim_hal.orbit import off_orbit_state
    return off_orbit_state(table, 0.0, xi0)


class _Build:
    """What the builders read: the options, config, lab sections, table, controller, clock
    and (a fleet member) the self-time tau0_s the plant starts on the orbit at."""

    def __init__(self, args, cfg, lab, table, ctl, clock, tau0_s: float | None) -> None:
        self.args, self.cfg, self.lab, self.table = args, cfg, lab, table
        self.ctl, self.clock, self.tau0_s = ctl, clock, tau0_s
        self.driver = None
        self.direct_ball = None             # made with the "direct" motor (`direct_parts`)
        self.made_plant = None

    @property
    def plant(self):
        if self.made_plant is None:
            self.made_plant = self._make_plant()
        return self.made_plant

    def _make_plant(self):
        """The simulated plant: on the orbit at tau0_s, held there until the first torque
        (`HeldOnOrbit`: the lab's launch onto the orbit), or at phase 0 off it by --xi0."""
        from sim_hal.plant import ButterflyPlant
        from tools.cmd_sim import plant_config
        if self.tau0_s is None:
            x0 = start_state(self.table, floats(self.args.xi0, 3, "--xi0"))
            return ButterflyPlant(self.cfg.plant, x0, plant_config(self.args, self.cfg.plant))
        from sim_hal.orbit import held_on_orbit
        return held_on_orbit(self.table, self.cfg.plant, plant_config(self.args, self.cfg.plant),
                             self.tau0_s)[0]

    def motor_config(self):
        try:
            return self.lab.motor.motor_config(
                encoder_stale_s=(self.args.stale_periods or 3.0) / self.args.rate,
                torque_limit_nm=self.ctl.law.lim,
                measure_period_s=self.lab.can.measure_period_s())
        except ValueError as exc:
            raise ConfigError(str(exc)) from None

    def dropouts(self) -> tuple:
        return tuple(tuple(floats(d, 2, "--dropout")) for d in self.args.dropout)


# motors -----------------------------------------------------------------------------------
def _can_motor(cls, b: _Build):
    mcfg = b.motor_config()
    try:
        bus = b.lab.can.bus_config()
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    sys.setswitchinterval(2e-4)     # hand the GIL to the CAN receive thread promptly
    return cls(mcfg, bus, b.clock)


def _servo_motor(cls, b: _Build):
    """The servo box of [servo] (endpoint required), [motor] sign and zero offset, the
    law's torque limit, the loop's encoder limit as its silence watchdog; a box-paced clock
    is attached to it with the loop's period as its window."""
    from hal.servo_motor import BoxPacedClock, ServoMotorConfig
    lab, a = b.lab, b.args
    if not lab.servo.endpoint:
        raise ConfigError("--backend servo needs the servo box's address: --servo-endpoint "
                          "HOST:PORT or [servo] endpoint (the lab's box: 192.168.7.2:11006)")
    try:
        scfg = ServoMotorConfig(endpoint=lab.servo.endpoint, sign=lab.motor.sign,
                                zero_offset_rad=lab.motor.zero_offset_rad,
                                torque_limit_nm=b.ctl.law.lim,
                                state_stale_s=(a.stale_periods or 3.0) / a.rate,
                                first_state_timeout_s=lab.servo.first_state_timeout_s,
                                connect_timeout_s=lab.servo.connect_timeout_s)
    except ValueError as exc:
        raise ConfigError(f"[servo]: {exc}") from None
    driver = cls(scfg, b.clock)
    if isinstance(b.clock, BoxPacedClock):
        b.clock.period_s = 1.0 / a.rate
        b.clock.attach(driver)
    return driver


def _sim_can_motor(cls, b: _Build):
    """The simulated drive mirrors [motor] (node id, gear ratio, sign, zero offset, torque
    constant, firmware), so the driver's conversions run as on the rig; [can] record_file
    (--can-record) records the simulated bus."""
    from sim_hal.can_drive_config import SimDriveConfig
    a, m = b.args, b.lab.motor
    try:
        dcfg = SimDriveConfig(can_drop=a.can_drop or 0.0, can_delay_s=a.can_delay or 0.0,
                              can_silence_at_s=a.can_silence_at, seed=a.seed,
                              bus_off_at_s=a.can_bus_off_at,
                              error_passive_at_s=a.can_error_passive_at,
                              node_id=m.node_id, gear_ratio=m.gear_ratio, sign=m.sign,
                              encoder_offset_turns=m.sign * m.gear_ratio * m.zero_offset_rad / TWO_PI,
                              torque_constant_nm_per_a=m.torque_constant_nm_per_a,
                              firmware=m.firmware, bitrate_bit_s=b.lab.can.bitrate_bit_s)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    return cls(b.plant, b.clock, dcfg, b.motor_config(), record_path=b.lab.can.record_file)


def direct_parts(plant, clock, **options):
    """The simulated robot every in-process simulated robot runs on: (DirectDrive, its ideal
    ball channel), see `sim_hal.direct_drive.direct_parts` (options: camera_rate_hz,
    camera_delay_s, noise, seeds, substeps, encoder and noise levels)."""
    from sim_hal.direct_drive import direct_parts as parts
    return parts(plant, clock, **options)


def _direct_drive(cls, b: _Build):
    drive, b.direct_ball = direct_parts(b.plant, b.clock, camera_rate_hz=b.args.camera_rate,
                                        camera_delay_s=b.args.delay, noise=b.args.noise,
                                        drive_seed=b.args.seed, ball_seed=b.args.seed + 1)
    drive.open()
    return drive


# ball sensors -----------------------------------------------------------------------------
def udp_ball(cls, listen: str, sender: str | None, clock=None):
    """A `UdpBallSensor` on loopback `listen` accepting `sender` (default: the
    `bfly sim-robot --ball-source` next to it; 'any': every local process)."""
    from sim_hal.ball_sensors import default_ball_source, parse_endpoint
    try:
        parse_endpoint(listen)
        sender = sender or default_ball_source(listen)
    except ValueError as exc:
        raise ConfigError(f"--ball-listen: {exc}") from None
    try:
        return cls(listen, sender=sender, clock=clock)
    except ValueError as exc:
        raise ConfigError(f"--ball-from: {exc}") from None


def _udp_ball(cls, b: _Build):
    return udp_ball(cls, b.args.ball_listen or "127.0.0.1:47001", b.args.ball_from, b.clock)


def _camera_ball(cls, b: _Build):
    calib = load_calibration(b.lab.camera)
    return cls(b.lab.camera.capture_config(), calib, b.clock, vartheta_at=b.ctl.vartheta_at)


def _ideal_ball(cls, b: _Build):
    from sim_hal.ball_sensors import BALL_NOISE_RAD
    a = b.args
    return cls(b.plant, b.clock, a.camera_rate, a.delay, BALL_NOISE_RAD if a.noise else 0.0,
               b.dropouts(), a.seed)


def _rendered_ball(cls, b: _Build):
    from sim_hal.camera import SimCameraConfig
    from vision.geometry import default_sim_calibration
    a, plant = b.args, b.plant
    try:
        ccfg = SimCameraConfig(fps_hz=a.camera_rate, latency_s=a.delay,
                               dropout_intervals_s=b.dropouts(), seed=a.seed,
                               exposure_s=min(0.004, 2 * a.delay, 1.0 / a.camera_rate))
    except ValueError as exc:
        raise ConfigError(f"camera: {exc}") from None
    return cls(ccfg, default_sim_calibration(), b.clock,
               lambda t: tuple(plant.state_at(t)[:2]), vartheta_at=b.ctl.vartheta_at)


def _tracker_ball(cls, b: _Build):
    """The lab's tracker at [tracker] endpoint (--tracker-endpoint)."""
    try:
        tcfg = b.lab.tracker.tracker_config()
    except ValueError as exc:
        raise ConfigError(f"[tracker]: {exc}") from None
    return cls(tcfg, b.clock)


def _direct_ball(cls, b: _Build):
    """The ball sensor `direct_parts` made with the "direct" motor."""
    if b.direct_ball is None:
        raise ConfigError("the direct ball channel needs the direct motor (a DirectDrive)")
    return b.direct_ball


#: role -> name -> builder(cls, _Build) -> the part (one per BACKENDS entry)
_BUILDERS = {
    "motor": {"can": _can_motor, "sim": _sim_can_motor, "direct": _direct_drive,
              "servo": _servo_motor},
    "ball": {"camera": _camera_ball, "udp": _udp_ball, "render": _rendered_ball,
             "ideal": _ideal_ball, "direct": _direct_ball, "tracker": _tracker_ball},
}


def build_robot(parts: Parts, args, cfg, lab, table, ctl, clock,
                tau0_s: float | None = None) -> Robot:
    """The robot `parts` names, built from `bfly run`'s options `args`, the config `cfg`,
    its lab sections `lab` (`tools.lab_config.lab_setup`), the gain table, the robot's
    Controller `ctl` (torque limit, vartheta_at for the camera) and the loop clock.
    tau0_s: a simulated fleet member starts on its orbit at this self-time. ConfigError
    for a bad setting; a driver that was built is closed if the ball sensor fails."""
    b = _Build(args, cfg, lab, table, ctl, clock, tau0_s)
    b.driver = _BUILDERS["motor"][parts.motor](load_backend("motor", parts.motor), b)
    try:
        ball = _BUILDERS["ball"][parts.ball](load_backend("ball", parts.ball), b)
    except BaseException:
        b.driver.close()
        raise
    return Robot(b.driver, ball, b.made_plant)


def load_calibration(camera):
    """The [camera] calibration_file, checked against the configured image size
    (ConfigError if missing, unreadable or of another size)."""
    from vision.geometry import CalibrationError, CameraCalibration
    if not camera.calibration_file:
        raise ConfigError("--ball camera needs the camera's calibration: set [camera] "
                          "calibration_file or --calib FILE (made by `bfly calibrate`); the "
                          "simulator's calibration would give a wrong varphi on a rig")
    try:
        calib = CameraCalibration.load(camera.calibration_file)
    except (OSError, ValueError, CalibrationError) as exc:
        raise ConfigError(f"calibration {camera.calibration_file}: {exc}") from None
    for key in ("width_px", "height_px"):
        want = getattr(camera, key)
        if want and want != getattr(calib, key):
            raise ConfigError(f"calibration {camera.calibration_file} is for "
                              f"{calib.width_px}x{calib.height_px} px, the camera is set to "
                              f"{camera.width_px or '?'}x{camera.height_px or '?'} px: "
                              "calibrate at the size you run")
    return calib


# the controller side of `bfly run` (also `bfly bench`'s lock-step robot) --------------------
def law_and_table(args, cfg):
    """(LawConfig, GainTable) from the options and config."""
    from tools.cmd_sim import law_config, load_table
    return law_config(args, cfg), load_table(args, cfg)


def controller(args, cfg, table, lc, member=None, nu0: int = 0):
    """The robot's Controller: its reference stage is the fleet agent in a fleet, else its
    own clock schedule h0 late."""
    import dataclasses

    from firmware_py.controller import ClockSchedule, Controller
    est = dataclasses.replace(cfg.estimator, mode=args.estimator)
    ref = member.agent() if member is not None else ClockSchedule(args.h0)
    return Controller(table, lc, est, cfg.plant, reference=ref, nu0=nu0)


def loop_config(args, lc):
    """The LoopConfig of --rate, --duration, --encoder-stale-periods and the law's limit."""
    from firmware_py.loop import LoopConfig
    try:
        return LoopConfig(rate_hz=args.rate, duration_s=args.duration,
                          torque_limit_nm=lc.torque_limit_nm,
                          encoder_stale_periods=getattr(args, "stale_periods", None) or 3.0)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
