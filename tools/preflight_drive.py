"""`bfly check`, what the drive and its interface report by themselves: the SocketCAN
link's facts (`ip -details link`) and the errors a drive holds latched (read before
anything is cleared: `bfly check` never clears what it finds)."""
from __future__ import annotations

import json
import shutil
import subprocess

from hal.can_codec import ERROR_TABLES, error_names

#: how a latched error is cleared once its cause is gone
CLEAR = ("then clear them: `bfly run --clear-errors` (clears and says so), or in odrivetool "
         "odrv0.clear_errors() (0.5.x: dump_errors(odrv0, True))")


def latched_verdict(axis_error: int, get_error: dict | None, fw: str) -> tuple[str, str, str, int]:
    """(status, value, fix, bits) of the drive's latched errors: the heartbeat's
    Axis_Error and the Get_Error answer's Active_Errors / Disarm_Reason (None: no answer).
    PASS without any; a WATCHDOG_TIMER_EXPIRED alone (a controller that went away without
    disarming) WARN; anything else FAIL naming the bits."""
    active = int(get_error["Active_Errors"]) if get_error else 0
    reason = int(get_error["Disarm_Reason"]) if get_error else 0
    bits = int(axis_error) | active
    detail = "" if get_error is None else (f"; Get_Error: active {error_names(active, fw)}, "
                                           f"disarm reason {error_names(reason, fw)}")
    if not bits:
        return "PASS", f"none latched (heartbeat {error_names(axis_error, fw)}{detail})", "", 0
    value = f"latched: 0x{bits:x} ({error_names(bits, fw)}){detail}"
    if bits == int(ERROR_TABLES[fw].WATCHDOG_TIMER_EXPIRED):
        return ("WARN", value + " - a controller stopped commanding without disarming",
                "bfly run clears this one by itself and says so; " + CLEAR, bits)
    return ("FAIL", value, "find and remove the cause first (ODrive's documentation of each "
            "error; DRV_FAULT: the gate driver - supply voltage, motor wiring, shorts), " + CLEAR,
            bits)


def socketcan_facts(channel: str) -> dict | None:
    """`ip -details -json link show CHANNEL`: up, state, bitrate (None if unknown)."""
    ip = shutil.which("ip")
    if ip is None:
        return None
    try:
        out = subprocess.run([ip, "-details", "-json", "link", "show", "dev", channel],
                             capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.TimeoutExpired):
        return None
    if out.returncode != 0:
        return {"exists": False, "error": out.stderr.strip()}
    try:
        link = json.loads(out.stdout)[0]
    except (ValueError, IndexError):
        return None
    info = link.get("linkinfo", {}).get("info_data", {})
    return {"exists": True, "up": "UP" in link.get("flags", []), "state": info.get("state"),
            "bitrate": info.get("bittiming", {}).get("bitrate"),
            "kind": link.get("linkinfo", {}).get("info_kind")}
