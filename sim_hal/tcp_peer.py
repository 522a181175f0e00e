"""Server-side client sockets of the simulated rig's TCP servers (`sim_hal.servo_box`,
`sim_hal.tracker_server`): one set-up and one bounded, non-blocking read for both."""
from __future__ import annotations

import socket

#: at most this many bytes read from a client per call (a flooding client costs one read)
READ_BYTES = 4096
#: the kernel send buffer per client: a client that stops reading fills it soon
SEND_BUFFER_BYTES = 8192


def configure_client(sock: socket.socket) -> None:
    """An accepted client: non-blocking, no Nagle delay, a small send buffer."""
    sock.setblocking(False)
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER_BYTES)


def receive(sock: socket.socket) -> tuple[bytes, str]:
    """(data, why): up to READ_BYTES received; b"" and why "" when nothing is there yet;
    b"" and a reason to drop the client when it failed or closed the connection."""
    try:
        data = sock.recv(READ_BYTES)
    except (BlockingIOError, InterruptedError):
        return b"", ""
    except OSError as exc:
        return b"", f"failed: {exc}"
    return (data, "") if data else (b"", "closed the connection")
