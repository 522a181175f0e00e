"""Bus faults: error frames decoded byte by byte, counted apart from decode errors, slcan
status reports, and a bus-off injected on the simulated bus stopping `bfly run`."""
import errno
import json
import time

import can
import pytest

from firmware_py.lifecycle import ExitCode, LifecycleState
from firmware_py.telemetry import read_telemetry
from hal.can_bus import CanBusConfig, CanLink, _no_buffer_space
from hal.can_motor import CanMotorConfig, CanMotorDriver
from hal.can_state import BusState, decode_error_frame, error_frame
from hal.interfaces import DriveFault, SimClock
from hal.slcan_status import status_frame
from sim_hal.slcan_server import SlcanServer
from tools.cli import main


def test_error_frames_decoded_byte_by_byte():
    # linux/can/error.h: CAN_ERR_BUSOFF 0x40; CAN_ERR_CRTL 0x04 + data[1] TX_PASSIVE 0x20;
    # counters in data[6], data[7]
    off = can.Message(arbitration_id=0x40, is_error_frame=True, data=bytes(8))
    assert decode_error_frame(off).state is BusState.BUS_OFF and decode_error_frame(off).is_fault
    passive = can.Message(arbitration_id=0x204, is_error_frame=True,
                          data=bytes([0, 0x20, 0, 0, 0, 0, 130, 7]))
    ev = decode_error_frame(passive)
    assert ev.state is BusState.PASSIVE and (ev.tx_errors, ev.rx_errors) == (130, 7)
    warn = can.Message(arbitration_id=0x04, is_error_frame=True, data=bytes([0, 0x08]))
    assert decode_error_frame(warn).state is BusState.WARNING and not decode_error_frame(warn).is_fault
    restarted = can.Message(arbitration_id=0x100, is_error_frame=True, data=b"")
    assert decode_error_frame(restarted).state is BusState.ACTIVE
    noack = can.Message(arbitration_id=0x20, is_error_frame=True, data=b"")
    assert decode_error_frame(noack).state is None and "no ACK" in decode_error_frame(noack).classes
    built = error_frame(BusState.BUS_OFF, 255, 3)
    assert built.arbitration_id & 0x40 and bytes(built.data)[6:] == bytes([255, 3])


def test_slcan_status_lines():
    assert decode_error_frame(status_frame("E3000FF00\r")).state is BusState.BUS_OFF
    ev = decode_error_frame(status_frame("E2310800C\r"))
    assert ev.state is BusState.PASSIVE and (ev.tx_errors, ev.rx_errors) == (0x80, 0x0C)
    assert "no ACK" in ev.classes
    assert decode_error_frame(status_frame("F20\r")).state is BusState.PASSIVE
    assert decode_error_frame(status_frame("F04")).state is BusState.WARNING
    assert decode_error_frame(status_frame("F00")).state is BusState.ACTIVE
    assert status_frame("Fzz") is None and status_frame("E9000000") is None


def test_no_buffer_space_recognised():
    assert _no_buffer_space(can.CanOperationError("Failed to transmit: [Errno 105] No buffer space available"))
    inner = OSError(errno.ENOBUFS, "No buffer space available")
    try:
        raise can.CanOperationError("send") from inner
    except can.CanOperationError as exc:
        assert _no_buffer_space(exc)
    assert not _no_buffer_space(can.CanOperationError("timed out"))


def test_error_frames_counted_not_decode_errors_and_stop_the_driver():
    chan = f"bf-{time.monotonic_ns()}"
    peer = can.Bus(interface="virtual", channel=chan)
    clock = SimClock()
    drv = CanMotorDriver(CanMotorConfig(), CanBusConfig(interface="virtual", channel=chan), clock)
    try:
        drv.open()
        peer.send(error_frame(BusState.WARNING, 97, 0))
        drv.read()
        drv.check(clock.now())               # a warning is counted, not a fault
        assert drv.stats["decode_errors"] == 0 and drv.stats["link"]["error_frames"] == 1
        peer.send(error_frame(BusState.BUS_OFF, 255, 0))
        drv.read()
        with pytest.raises(DriveFault, match=r"bus-off.*restart-ms 100"):
            drv.check(clock.now())
        assert drv.stats["decode_errors"] == 0 and drv.stats["link"]["error_frames"] == 2
    finally:
        drv.close()
        peer.shutdown()


def test_slcan_server_reports_injected_bus_state():
    """The simulated bus's error frame crosses slcan as an E report, F reflects it."""
    chan = f"bf-{time.monotonic_ns()}"
    drive_side = can.Bus(interface="virtual", channel=chan)
    with SlcanServer(can.Bus(interface="virtual", channel=chan), owns_bus=True) as srv:
        link = CanLink.open(CanBusConfig(interface="slcan", channel=srv.url))
        try:
            t0 = time.monotonic()
            # frames reach the client only once it has opened the channel (python-can's slcan
            # sends its `O` after connecting): wait for that, not just for the connection
            while not srv.channel_open and time.monotonic() - t0 < 5:
                time.sleep(0.01)
            drive_side.send(error_frame(BusState.PASSIVE, 128, 0))
            t0 = time.monotonic()
            while link.bus_fault is None and time.monotonic() - t0 < 5:
                link.drain()
                time.sleep(0.01)
            assert link.bus_state is BusState.PASSIVE and "error-passive" in link.bus_fault
            assert link.request_status()
            t0 = time.monotonic()
            while link.stats["error_frames"] < 2 and time.monotonic() - t0 < 5:
                link.drain()
                time.sleep(0.01)
            assert link.stats["error_frames"] == 2 and link.bus_state is BusState.PASSIVE
        finally:
            link.close()
    drive_side.shutdown()


def _run(tmp_path, *args):
    out, tel = tmp_path / "m.json", tmp_path / "tel.csv"
    rc = main(["run", "--backend", "sim", "--quiet", "--json", str(out), "--telemetry", str(tel),
               "--camera", "ideal", "--h0", "1"] + list(args))
    return rc, json.loads(out.read_text()), tel


@pytest.mark.parametrize("opt,what", [("--can-bus-off-at", "bus-off"),
                                      ("--can-error-passive-at", "error-passive")])
def test_injected_bus_fault_stops_run_within_three_periods(tmp_path, opt, what):
    rc, m, tel_path = _run(tmp_path, "--duration", "4", opt, "2.0")
    assert rc == ExitCode.DRIVE_FAULT
    assert what in m["stop_reason"] and "ip link set can0 type can restart-ms 100" in m["stop_reason"]
    tel = read_telemetry(tel_path)
    # the simulated drive starts its clock when the bus opens, at loop time 0
    assert tel["t_start_s"][-1] - 2.0 <= 3 / 500 + 1e-9
    assert tel["state"][-1] == LifecycleState.STOPPED and tel["torque_cmd_nm"][-1] == 0.0
    trailer = tel_path.read_text().rstrip().splitlines()[-1]
    assert what in trailer                       # flushed, with its trailer
