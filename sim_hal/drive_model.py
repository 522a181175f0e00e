"""What the simulated drive measures about itself: motor current, DC bus, temperatures.

A small electrical and thermal model of an ODrive axis driving a BLDC motor, advanced by
`sim_hal.can_drive.SimulatedDrive` with the torque it applies and the motor's speed, and
read when the drive answers Get_Iq / Get_Bus_Voltage_Current / Get_Temperature:

  Iq           = motor torque / Kt                           (A; Kt in N*m/A)
  P_bus        = torque * omega_motor + 1.5 * R_phase * Iq^2 (W: mechanical + copper)
  I_bus        = P_bus / V_bus (negative when braking: regeneration)
  V_bus        = V_supply - R_source * I_bus
  T_fet, T_mot : first-order thermal lags towards T_ambient + R_th * P_loss, with
                 P_loss(FET) = P_idle + k_fet * Iq^2, P_loss(motor) = 1.5 * R_phase * Iq^2
                 (exact for a loss held constant over the step).

Parameters (`DriveModelParams`) default to an ODrive with a D5065-270KV motor (Kt = 8.27 /
270 N*m/A, 39 mOhm) on a 24 V supply; `overheat_at_s` / `overheat_c` inject an
over-temperature: from that time the FET reads that much hotter.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from gains.config_validation import require_finite, require_positive

__all__ = ["DriveModelParams", "DriveModel"]


@dataclass(frozen=True)
class DriveModelParams:
    """The model's constants (units in the names; see module doc)."""

    kt_nm_per_a: float = 8.27 / 270.0
    phase_resistance_ohm: float = 0.039
    supply_voltage_v: float = 24.0
    source_resistance_ohm: float = 0.05
    ambient_c: float = 25.0
    fet_idle_loss_w: float = 0.5
    fet_loss_w_per_a2: float = 0.01
    fet_c_per_w: float = 2.0
    fet_tau_s: float = 60.0
    motor_c_per_w: float = 3.0
    motor_tau_s: float = 300.0
    overheat_at_s: float | None = None
    overheat_c: float = 80.0

    def __post_init__(self) -> None:
        for name in ("kt_nm_per_a", "supply_voltage_v", "fet_tau_s", "motor_tau_s"):
            require_positive(name, getattr(self, name))
        for name in ("phase_resistance_ohm", "source_resistance_ohm", "fet_idle_loss_w",
                     "fet_loss_w_per_a2", "fet_c_per_w", "motor_c_per_w"):
            require_positive(name, getattr(self, name), allow_zero=True)
        require_finite("ambient_c", self.ambient_c)
        require_finite("overheat_c", self.overheat_c)
        if self.overheat_at_s is not None:
            require_finite("overheat_at_s", self.overheat_at_s)


class DriveModel:
    """The drive's electrical and thermal state (see module doc). `advance(t, dt, ...)`
    with the motor torque (N*m) and speed (rad/s) held over [t, t + dt]; the answers as
    DBC signal dicts."""

    def __init__(self, params: DriveModelParams | None = None) -> None:
        self.p = params or DriveModelParams()
        self.t = 0.0
        self.iq_setpoint_a = 0.0
        self.iq_a = 0.0
        self.bus_current_a = 0.0
        self.bus_voltage_v = self.p.supply_voltage_v
        self.fet_c = self.motor_c = self.p.ambient_c

    def advance(self, t: float, dt: float, torque_nm: float, omega_rad_s: float,
                setpoint_nm: float) -> None:
        p = self.p
        self.t = t + dt
        self.iq_setpoint_a = setpoint_nm / p.kt_nm_per_a
        iq = self.iq_a = torque_nm / p.kt_nm_per_a
        copper = 1.5 * p.phase_resistance_ohm * iq * iq
        power = torque_nm * omega_rad_s + copper
        # V = Vs - Rs * P / V  ->  V^2 - Vs V + Rs P = 0 (the larger root; clamped if P is absurd)
        disc = p.supply_voltage_v ** 2 - 4.0 * p.source_resistance_ohm * power
        self.bus_voltage_v = 0.5 * (p.supply_voltage_v + math.sqrt(max(disc, 0.0)))
        self.bus_current_a = power / self.bus_voltage_v
        if dt > 0:
            fet_loss = p.fet_idle_loss_w + p.fet_loss_w_per_a2 * iq * iq
            self.fet_c = _lag(self.fet_c, p.ambient_c + p.fet_c_per_w * fet_loss, dt, p.fet_tau_s)
            self.motor_c = _lag(self.motor_c, p.ambient_c + p.motor_c_per_w * copper, dt, p.motor_tau_s)

    def iq_signals(self) -> dict:
        return {"Iq_Setpoint": self.iq_setpoint_a, "Iq_Measured": self.iq_a}

    def bus_signals(self) -> dict:
        return {"Bus_Voltage": self.bus_voltage_v, "Bus_Current": self.bus_current_a}

    def temperature_signals(self) -> dict:
        p = self.p
        hot = p.overheat_c if p.overheat_at_s is not None and self.t >= p.overheat_at_s else 0.0
        return {"FET_Temperature": self.fet_c + hot, "Motor_Temperature": self.motor_c}


def _lag(x: float, target: float, dt: float, tau: float) -> float:
    return target + (x - target) * math.exp(-dt / tau)
