"""The drive's own measurements over CAN Simple: which requests, when, what they mean.

`MeasurementRequests(config, now)` is `hal.can_motor.CanMotorDriver`'s bookkeeping: `due(now)`
names the next RTR request (Get_Torques, Get_Iq, Get_Bus_Voltage_Current, Get_Temperature in
turn, spaced so that each goes once per `measure_period_s`; 0.5.x has no Get_Torques),
`on_answer(signals, t)` folds an answer into `value` (a `DriveMeasurement`, torques
converted to the output: sign * gear ratio * (Kt where bfly sends current)), and `fault()`
says why the reported temperatures or bus voltage are beyond the config's limits.
"""
from __future__ import annotations

import dataclasses
import math

from hal.interfaces import DriveMeasurement

__all__ = ["MEASURED", "REQUESTS", "MeasurementRequests"]

#: the measurement requests per firmware line, in the order they are sent
REQUESTS = {"0.6": ("Get_Torques", "Get_Iq", "Get_Bus_Voltage_Current", "Get_Temperature"),
            "0.5": ("Get_Iq", "Get_Bus_Voltage_Current", "Get_Temperature")}
#: every message whose answer is a measurement
MEASURED = REQUESTS["0.6"]


class MeasurementRequests:
    """See module doc. config: a `CanMotorConfig` (measure_period_s, firmware, sign,
    gear_ratio, torque_constant_nm_per_a, node_id and the limits)."""

    def __init__(self, config, now: float) -> None:
        self.config = config
        self.value = DriveMeasurement()
        self._names = REQUESTS.get(config.firmware, REQUESTS["0.6"])
        self._i = 0
        self.next_t = now if config.measure_period_s > 0 else math.inf
        kt = config.torque_constant_nm_per_a or 1.0
        self._k = config.sign * config.gear_ratio * kt

    def due(self, now: float, failed: bool = False) -> str | None:
        """The request to send now (and the next one scheduled), or None."""
        if now < self.next_t:
            return None
        period = self.config.measure_period_s
        self.next_t = now + period / len(self._names)
        if failed:
            return None
        name = self._names[self._i % len(self._names)]
        self._i += 1
        return name

    def request(self, now: float, link, codec, stats) -> None:
        """Send the request `due` now on the `hal.can_bus.CanLink` (counted in `stats`)."""
        from hal.can_bus import CanLinkError
        name = self.due(now, bool(link.failed))
        if name is None:
            return
        try:
            link.send(codec.encode_request(self.config.node_id, name))
        except CanLinkError:
            stats["tx_errors"] += 1
            return
        stats["frames_tx"] += 1
        stats["measure_requests"] += 1

    def on_answer(self, sig, t: float) -> None:
        """An answer's signals (any of MEASURED) at receive time t."""
        if "Torque_Estimate" in sig:
            values = {"torque_target_nm": self._k * sig["Torque_Target"],
                      "torque_nm": self._k * sig["Torque_Estimate"]}
        elif "Iq_Measured" in sig:
            values = {"iq_setpoint_a": sig["Iq_Setpoint"], "iq_a": sig["Iq_Measured"]}
        elif "Bus_Voltage" in sig:
            values = {"bus_voltage_v": sig["Bus_Voltage"], "bus_current_a": sig["Bus_Current"]}
        elif "FET_Temperature" in sig:
            values = {"fet_temp_c": sig["FET_Temperature"], "motor_temp_c": sig["Motor_Temperature"]}
        else:
            return
        self.value = dataclasses.replace(self.value, t=t, **values)

    def fault(self, now: float | None = None) -> str | None:
        """A reported temperature at or above, or a bus voltage below, the config's
        limits (0: none) as one line; None (also while a quantity is not reported yet)."""
        m, cfg = self.value, self.config
        n = cfg.node_id
        for what, value, limit, key in (
                ("FET temperature", m.fet_temp_c, cfg.max_fet_temp_c, "max_fet_temp_c"),
                ("motor temperature", m.motor_temp_c, cfg.max_motor_temp_c, "max_motor_temp_c")):
            if limit > 0 and value >= limit:
                return (f"drive node {n} over temperature: {what} {value:.1f} degC >= {limit:g} degC "
                        f"([motor] {key}), stopped before the drive's own trip")
        v, limit = m.bus_voltage_v, cfg.min_bus_voltage_v
        if limit > 0 and v < limit:
            return (f"drive node {n} under voltage: bus {v:.2f} V < {limit:g} V "
                    f"([motor] min_bus_voltage_v), stopped before the drive's own trip")
        return None
