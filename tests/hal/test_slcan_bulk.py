"""hal.slcan_bulk: python-can's slcan bus reading all waiting bytes per call, against a
plain TCP peer on loopback that writes slcan ASCII the way an adapter does."""
from __future__ import annotations

import socket
import threading
import time

import pytest

from hal.can_bus import CanBusConfig, _shutdown_bus, open_python_can_bus


class Peer:
    """A loopback TCP server that accepts one client and lets the test write bytes."""

    def __init__(self) -> None:
        self.srv = socket.socket()
        self.srv.bind(("127.0.0.1", 0))
        self.srv.listen(1)
        self.port = self.srv.getsockname()[1]
        self.conn: socket.socket | None = None
        self.got = bytearray()
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        self.conn, _ = self.srv.accept()
        self.conn.settimeout(0.2)
        while True:
            try:
                data = self.conn.recv(4096)
            except socket.timeout:
                continue
            except OSError:
                return
            if not data:
                return
            self.got.extend(data)

    def write(self, data: bytes) -> None:
        deadline = time.monotonic() + 2.0
        while self.conn is None and time.monotonic() < deadline:
            time.sleep(0.005)
        self.conn.sendall(data)

    def close(self) -> None:
        for s in (self.conn, self.srv):
            if s is not None:
                s.close()


@pytest.fixture
def bus_and_peer():
    peer = Peer()
    bus = open_python_can_bus(CanBusConfig(interface="slcan",
                                           channel=f"socket://127.0.0.1:{peer.port}"))
    yield bus, peer
    _shutdown_bus(bus)               # its goodbye ("C") may fail once the peer hung up
    peer.close()


def test_bulk_reader_is_the_default_for_slcan(bus_and_peer):
    from hal.slcan_bulk import BulkSlcanBus
    bus, _ = bus_and_peer
    assert isinstance(bus, BulkSlcanBus)


def test_a_burst_in_one_segment_gives_every_frame_in_order(bus_and_peer):
    bus, peer = bus_and_peer
    frames = b"".join(b"t%03X8%016X\r" % (0x20 + i, i * 0x0101010101010101) for i in range(40))
    peer.write(frames + b"\r" + b"\a" + b"T1FFFFFFF2ABCD\r")
    got = []
    deadline = time.monotonic() + 3.0
    while len(got) < 41 and time.monotonic() < deadline:
        m = bus.recv(timeout=0.1)
        if m is not None:
            got.append(m)
    assert [m.arbitration_id for m in got[:40]] == [0x20 + i for i in range(40)]
    assert all(bytes(m.data) == (i * 0x0101010101010101).to_bytes(8, "big")
               for i, m in enumerate(got[:40]))
    # the OK (CR) and error (BEL) replies carry no frame; the extended frame follows them
    last = got[40]
    assert last.is_extended_id and last.arbitration_id == 0x1FFFFFFF
    assert bytes(last.data) == b"\xab\xcd"


def test_a_frame_split_across_segments_is_joined(bus_and_peer):
    bus, peer = bus_and_peer
    peer.write(b"t1232AB")
    assert bus.recv(timeout=0.05) is None           # incomplete: nothing yet
    peer.write(b"CD\r")
    m = bus.recv(timeout=1.0)
    assert m is not None and m.arbitration_id == 0x123 and bytes(m.data) == b"\xab\xcd"


def test_recv_with_zero_timeout_returns_at_once_when_idle(bus_and_peer):
    bus, _ = bus_and_peer
    t0 = time.monotonic()
    assert bus.recv(timeout=0) is None
    assert time.monotonic() - t0 < 0.05


def test_sending_still_writes_slcan_ascii(bus_and_peer):
    import can
    bus, peer = bus_and_peer
    bus.send(can.Message(arbitration_id=0x0AC, data=b"\x01\x02", is_extended_id=False))
    deadline = time.monotonic() + 2.0
    while b"t0AC20102\r" not in peer.got and time.monotonic() < deadline:
        time.sleep(0.01)
    assert b"t0AC20102\r" in peer.got


def test_a_peer_that_hangs_up_is_an_error(bus_and_peer):
    import can
    bus, peer = bus_and_peer
    peer.write(b"")
    peer.conn.close()
    with pytest.raises(can.CanOperationError):
        for _ in range(50):
            bus.recv(timeout=0.05)


def _recv_frame(bus, arb_id: int, timeout_s: float):
    """The first received frame with `arb_id` within timeout_s (None if none)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        m = bus.recv(timeout=0.05)
        if m is not None and m.arbitration_id == arb_id:
            return m
    return None


def test_a_megabyte_of_garbage_is_dropped_and_counted(bus_and_peer):
    """Bug 16.1: the old reader reran a regex over its whole buffer on every read -
    quadratic in a line without terminator (16 KB took 3 s, 64 KB 44 s). 512 KB without
    a terminator and 512 KB of random bytes are dropped (and counted), and the frame sent
    after them arrives intact. (The speed itself: `bfly bench control`, figures
    slcan_garbage_*.)"""
    import random
    bus, peer = bus_and_peer
    rng = random.Random(16)
    no_term = bytes(rng.choice(b"0123456789ABCDEFtxyz") for _ in range(1 << 19))
    noise = rng.randbytes(1 << 19)
    peer.write(b"t1011AA\r" + no_term + noise + b"\rt1232ABCD\r")
    first = _recv_frame(bus, 0x101, 5.0)
    assert first is not None and bytes(first.data) == b"\xaa"
    m = _recv_frame(bus, 0x123, 10.0)
    assert m is not None and bytes(m.data) == b"\xab\xcd"
    # the unterminated half is one overlong line; the random half splits into many
    assert bus.garbage_lines > 1000
    assert bus.garbage_bytes >= len(no_term) + len(noise) - 20_000


def test_a_malformed_frame_line_is_garbage_not_a_dead_link(bus_and_peer):
    """python-can's own parser raises on 'tXYZ...' (int('XYZ', 16)) inside recv, which the
    CAN link took for a dead adapter. Malformed frames (bad hex, DLC 9, data shorter or
    longer than the DLC, id above 11 bits) are dropped and counted."""
    bus, peer = bus_and_peer
    bad = [b"tXYZ2ABCD", b"t1239" + b"00" * 9, b"t1232AB", b"t1232ABCDEF", b"t8001AB",
           b"T2000000001AB", b"r12", b"d1231AB", b"\xff\xfe"]
    peer.write(b"\r".join(bad) + b"\rt1232ABCD\r")
    m = _recv_frame(bus, 0x123, 3.0)
    assert m is not None and bytes(m.data) == b"\xab\xcd"
    assert bus.garbage_lines == len(bad)


def test_the_reader_keeps_replies_and_frames_with_timestamps():
    """What passes the filter: frames (with python-can's optional 4-digit timestamp) and
    the adapter's version / serial / status replies; z/Z acknowledgements and empty lines
    are dropped without counting as garbage."""
    from hal.slcan_bulk import LineFilter
    p = LineFilter()
    got = []
    for piece in (b"t1232ABCD12", b"34\rz\rZ\r\r\aV1013\rNA1B2\rF00\rE10000805\rr7FF0\rT1FFFFFFF0\r",
                  b"x" * 40, b"y" * 40, b"\rt0011AB\r"):
        p.take(piece, got.append)
    assert got == ["t1232ABCD1234\r", "V1013\r", "NA1B2\r", "F00\r", "E10000805\r", "r7FF0\r",
                   "T1FFFFFFF0\r", "t0011AB\r"]
    assert p.garbage_lines == 1 and p.garbage_bytes == 80
