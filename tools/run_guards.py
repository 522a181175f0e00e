"""`bfly run`'s decisions before the first tick, each said in one line at the start.

- The encoder watchdog (`encoder_watchdog`): how old the newest encoder sample may be
  before the robot stops. 3 control periods (6 ms at 500 Hz) where the loop's clock cannot
  be held up by the host: the simulated clock, or the loop at real-time priority; without
  real time `NON_REALTIME_ENCODER_STALE_S` (0.1 s, the drive's own command watchdog of
  docs/lab.md): a process under the normal scheduler - its CAN receive thread, or a
  simulated drive's process - is descheduled for several ms on a busy host, and the
  README's HIL pair stopped on "encoder stale ... 6.3 ms (limit 6.00 ms)" in most runs on a
  quiet 2-core host. `--encoder-stale-periods N` sets it outright.
- The drive's latched errors (`inspect_drive`): read before anything is cleared (the
  first heartbeat's Axis_Error, Get_Error's Active_Errors and Disarm_Reason). A
  WATCHDOG_TIMER_EXPIRED alone - what a controller leaves that went away without
  disarming - is cleared and said; anything else refuses to arm (`DriveRefused`, exit 4)
  unless `--clear-errors`, which clears and says what it cleared.
"""
from __future__ import annotations

#: the encoder age limit of a loop that does not run at real-time priority, s
NON_REALTIME_ENCODER_STALE_S = 0.1
#: the periods of the encoder age limit where the loop's clock cannot be held up
REALTIME_STALE_PERIODS = 3.0


class DriveRefused(Exception):
    """The drive holds errors `bfly run` does not clear by itself (the message says which)."""


def encoder_watchdog(stale_periods: float | None, rate_hz: float, simulated: bool,
                     applied: dict) -> tuple[float, str]:
    """(periods, the start-up line) of the encoder age limit: stale_periods if given, else
    3 periods on a simulated clock or with the loop at SCHED_FIFO/RR (`applied`: the
    real-time report's `applied`), else NON_REALTIME_ENCODER_STALE_S (see module doc)."""
    period_ms = 1e3 / rate_hz
    if stale_periods is not None:
        p, why = float(stale_periods), "--encoder-stale-periods"
    elif simulated:
        p, why = REALTIME_STALE_PERIODS, "3 periods: the simulated clock"
    elif applied.get("sched_policy") in ("SCHED_FIFO", "SCHED_RR"):
        p, why = REALTIME_STALE_PERIODS, f"3 periods: the loop runs at {applied['sched_policy']}"
    else:
        p = max(REALTIME_STALE_PERIODS, NON_REALTIME_ENCODER_STALE_S * rate_hz)
        why = ("the loop is not real time (--realtime / [realtime] enabled for 3 periods; "
               "--encoder-stale-periods to choose)")
    return p, f"encoder watchdog {p * period_ms:.3g} ms ({why})"


def _poll(driver, clock, until, wait_s: float):
    """Read the driver until until() gives a value (returned) or wait_s passed (None)."""
    t_end = clock.now() + wait_s
    while True:
        driver.read()
        got = until()
        if got is not None or clock.now() >= t_end:
            return got
        clock.sleep_until(clock.now() + 0.002)


def inspect_drive(driver, clock, clear_errors: bool, say) -> dict | None:
    """The drive's latched errors before arming (module doc); say(text) is told what was
    cleared. Returns {"latched": bits, "cleared": bool, "get_error": [active, reason] or
    None}, or None if the drive sent no heartbeat within its timeout (the loop's own
    supervision then stops the run naming the node ids heard). Raises DriveRefused."""
    from hal.can_codec import ERROR_TABLES, error_names
    cfg = driver.config
    first = _poll(driver, clock, lambda: driver.latched_errors, cfg.heartbeat_timeout_s)
    if first is None:
        return None
    if first[1] is None:                # the Get_Error answer (0.5.x may not have one)
        _poll(driver, clock, lambda: driver.latched_errors[1], 0.05)
    axis, report = driver.latched_errors
    bits = axis | (report[0] if report else 0)
    out = {"latched": bits, "cleared": False, "get_error": list(report) if report else None}
    if not bits:
        return out
    fw, n = cfg.firmware, cfg.node_id
    what = f"0x{bits:x} ({error_names(bits, fw)})" + (
        f", disarm reason {error_names(report[1], fw)}" if report else "")
    watchdog_only = bits == int(ERROR_TABLES[fw].WATCHDOG_TIMER_EXPIRED)
    if not (clear_errors or watchdog_only):
        raise DriveRefused(
            f"refused to arm: drive node {n} holds latched errors {what}; find and remove "
            "the cause (`bfly check` names them), then run with --clear-errors (or "
            "odrivetool odrv0.clear_errors())")
    driver.clear_errors()
    clean = _poll(driver, clock, lambda: _clean(driver), cfg.heartbeat_timeout_s)
    say(f"cleared drive node {n}'s latched errors {what}"
        + (" (a controller went away without disarming)" if watchdog_only and not clear_errors
           else " (--clear-errors)")
        + ("" if clean else "; the drive still reports an error"))
    out["cleared"] = True
    return out


def _clean(driver):
    """True once a heartbeat after the clear reports no error, else None."""
    s = driver.read()
    return True if s is not None and s.error_code == 0 else None


__all__ = ["encoder_watchdog", "inspect_drive", "DriveRefused", "NON_REALTIME_ENCODER_STALE_S"]
