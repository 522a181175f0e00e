"""The `sim` motor backend: the real `CanMotorDriver` wired to a `SimulatedDrive` on a
private python-can virtual channel (lock-step on a SimClock, else real time in a thread)."""
from __future__ import annotations

import uuid

from hal.can_bus import CanBusConfig
from hal.can_motor import CanMotorConfig, CanMotorDriver
from hal.interfaces import Clock, SimClock
from sim_hal.can_drive import SimulatedDrive
from sim_hal.can_drive_config import SimDriveConfig
from sim_hal.plant_protocol import FramePlant


class SimulatedCanMotor(CanMotorDriver):
    """The real CAN driver and codec wired to a SimulatedDrive on a private virtual bus.

    The `sim` motor backend: the loop talks to `CanMotorDriver` exactly as on hardware.
    plant: the FramePlant the drive turns. clock: a SimClock runs the drive in lock-step
    (it follows the clock); any other Clock runs it in real time in a thread.
    drive_config / motor_config: defaults SimDriveConfig() / CanMotorConfig(node_id of
    the drive). channel: the virtual channel name (default: a fresh private one).
    record_path: record the bus traffic (see hal.can_bus.CanBusConfig).
    `drive` is the SimulatedDrive while open (for tests and fault injection).
    """

    def __init__(self, plant: FramePlant, clock: Clock,
                 drive_config: SimDriveConfig | None = None,
                 motor_config: CanMotorConfig | None = None, channel: str = "",
                 record_path: str = "") -> None:
        self.drive_config = drive_config or SimDriveConfig()
        motor_config = motor_config or CanMotorConfig(node_id=self.drive_config.node_id)
        if motor_config.node_id != self.drive_config.node_id:
            raise ValueError(f"motor node_id {motor_config.node_id} != simulated drive "
                             f"node_id {self.drive_config.node_id}")
        channel = channel or f"bfly-sim-{uuid.uuid4().hex}"
        super().__init__(motor_config, CanBusConfig(interface="virtual", channel=channel,
                                                    record_path=record_path), clock)
        self.plant = plant
        self.drive: SimulatedDrive | None = None
        self._drive_bus = None

    def _drive_side_bus(self):
        """The simulated drive's end of the virtual channel (a subclass may wrap it)."""
        import can
        return can.Bus(interface="virtual", channel=self._bus_arg.channel)

    def _open_hook(self) -> None:
        self._drive_bus = self._drive_side_bus()
        self.drive = SimulatedDrive(self.drive_config, self.plant, self._drive_bus, self.codec)
        try:
            if isinstance(self.clock, SimClock):
                self.drive.attach(self.clock)
            else:
                self.drive.start_realtime()
            super()._open_hook()
        except Exception:
            self._stop_drive()
            raise

    def _close_hook(self) -> None:
        try:
            super()._close_hook()
        finally:
            self._stop_drive()

    def _stop_drive(self) -> None:
        if self.drive is not None:
            self.drive.close()
        if self._drive_bus is not None:
            self._drive_bus.shutdown()
        self.drive, self._drive_bus = None, None
