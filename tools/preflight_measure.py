"""`bfly check`, the drive's own measurements: bus voltage and current, FET and motor
temperature, Iq and (0.6) the torque estimate, asked for by RTR request as the loop asks
for them (`[can] measure_rate_hz`), judged against the [motor] limits the run stops at.

    drive_measurements(probe, fw) -> (status, value, fix, data) of the "drive measures"
    Check (probe: a tools.preflight_can.CanProbe)
"""
from __future__ import annotations

import math
import time

from hal.can_codec import CanDecodeError

__all__ = ["drive_measurements", "REQUESTS"]

#: request -> its signals, per firmware line (0.5.x has no Get_Torques)
REQUESTS = {"Get_Bus_Voltage_Current": ("Bus_Voltage", "Bus_Current"),
            "Get_Temperature": ("FET_Temperature", "Motor_Temperature"),
            "Get_Iq": ("Iq_Setpoint", "Iq_Measured"),
            "Get_Torques": ("Torque_Target", "Torque_Estimate")}


def _ask(probe, names, wait_s: float) -> dict:
    """Request each of `names` (again every 0.1 s) until all answered or wait_s: {name: signals}."""
    got: dict = {}
    t_end = time.monotonic() + wait_s
    next_ask = 0.0
    while len(got) < len(names) and time.monotonic() < t_end:
        if time.monotonic() >= next_ask:
            for n in names:
                if n not in got:
                    probe._request(n)
            next_ask = time.monotonic() + 0.1
        time.sleep(0.005)
        for msg in probe.link.drain():
            try:
                frame = probe.codec.decode_message(msg)
            except CanDecodeError:
                continue
            if frame.node_id == probe.node and not frame.is_request and frame.name in names:
                got[frame.name] = dict(frame.signals)
    return got


def drive_measurements(probe, fw: str, wait_s: float = 1.0):
    """What the drive measures: FAIL beyond a [motor] limit, WARN if it does not answer
    some of the requests; (status, value, fix, data)."""
    names = [n for n in REQUESTS if not (n == "Get_Torques" and fw == "0.5")]
    got = _ask(probe, names, wait_s)
    m = probe.lab.motor
    parts, data, fails = [], {}, []
    if "Get_Bus_Voltage_Current" in got:
        v, i = got["Get_Bus_Voltage_Current"]["Bus_Voltage"], got["Get_Bus_Voltage_Current"]["Bus_Current"]
        parts.append(f"bus {v:.2f} V {i:+.2f} A")
        data.update(bus_voltage_v=v, bus_current_a=i)
        if m.min_bus_voltage_v > 0 and v < m.min_bus_voltage_v:
            fails.append(f"bus voltage {v:.2f} V < [motor] min_bus_voltage_v {m.min_bus_voltage_v:g} V")
    if "Get_Temperature" in got:
        tf, tm = got["Get_Temperature"]["FET_Temperature"], got["Get_Temperature"]["Motor_Temperature"]
        parts.append(f"FET {tf:.1f} degC, motor {tm:.1f} degC")
        data.update(fet_temp_c=tf, motor_temp_c=tm)
        for what, t, lim, key in (("FET", tf, m.max_fet_temp_c, "max_fet_temp_c"),
                                  ("motor", tm, m.max_motor_temp_c, "max_motor_temp_c")):
            if lim > 0 and t >= lim:
                fails.append(f"{what} temperature {t:.1f} degC >= [motor] {key} {lim:g} degC")
    if "Get_Iq" in got:
        parts.append(f"Iq {got['Get_Iq']['Iq_Measured']:+.2f} A")
        data["iq_a"] = got["Get_Iq"]["Iq_Measured"]
    if "Get_Torques" in got:
        k = m.sign * m.gear_ratio * (m.torque_constant_nm_per_a or 1.0)
        tq = k * got["Get_Torques"]["Torque_Estimate"]
        parts.append(f"torque {tq:+.3f} N*m")
        data["torque_nm"] = tq
    missing = [n for n in names if n not in got]
    value = "; ".join(parts) if parts else "no answer"
    if missing:
        value += f" (no answer to {', '.join(missing)} within {wait_s:g} s)"
    if fails:
        fix = "; ".join(fails) + ": let the drive cool / check the supply before a run"
        return "FAIL", value, fix, data
    if missing:
        hint = ("a drive that does not answer these leaves the drv_* telemetry columns empty "
                "and the [motor] temperature / voltage limits unchecked; [can] measure_rate_hz = 0 "
                "stops asking")
        return "WARN", value, hint, data
    finite = all(math.isfinite(x) for x in data.values())
    return "PASS" if finite else "WARN", value, "", data
