"""`bfly robust --scheduler`: is a Dask scheduler really at this address?

`distributed.Client` trusts what it connects to: a server that accepts and never answers
keeps it waiting, and a server that answers garbage makes it size a buffer from the
first 8 bytes it reads (7 EiB from an HTTP reply). `probe_scheduler` connects first and
reads the scheduler's greeting with a timeout and a size limit, so each failure is one
line naming the scheduler: no listener, no answer, a wrong scheme, not a Dask scheduler.
"""
from __future__ import annotations

import socket
import struct

#: seconds to connect to a scheduler and for its first answer
PROBE_TIMEOUT_S = 10.0
#: the largest greeting a scheduler sends (its handshake is ~60 bytes)
_GREETING_MAX = 1 << 16


def scheduler_address(text: str) -> tuple[str, str, int]:
    """'tcp://HOST:PORT' (or 'HOST:PORT') -> (address, host, port); RuntimeError otherwise."""
    text = str(text or "").strip()
    scheme, sep, rest = text.rpartition("://")
    if sep and scheme != "tcp":
        raise RuntimeError(f"--scheduler {text}: only tcp://HOST:PORT is supported "
                           f"(not {scheme}://)")
    host, _, port = rest.rpartition(":")
    host = host.strip("[]")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise RuntimeError(f"--scheduler {text}: expected tcp://HOST:PORT, e.g. tcp://127.0.0.1:8786")
    return f"tcp://{rest}", host, int(port)


def probe_scheduler(text: str, timeout_s: float = PROBE_TIMEOUT_S) -> str:
    """Connect to the scheduler at `text` and read its greeting (a Dask scheduler speaks
    first: an 8-byte length, then msgpack frames holding its handshake), within timeout_s
    for the connection and timeout_s for the answer. Returns the address for
    `distributed.Client`; RuntimeError (one line naming the scheduler) when nothing
    listens, nothing answers, or what answers is not a Dask scheduler - so distributed
    never waits forever nor sizes a buffer from a garbage length."""
    address, host, port = scheduler_address(text)
    try:
        sock = socket.create_connection((host, port), timeout=timeout_s)
    except socket.timeout:
        raise RuntimeError(f"scheduler {address}: no connection within {timeout_s:g} s") from None
    except OSError as exc:
        raise RuntimeError(f"scheduler {address}: cannot connect: {exc.strerror or exc}") from None
    try:
        sock.settimeout(timeout_s)
        head = _recv(sock, 8, address, timeout_s)
        n = struct.unpack("<Q", head)[0]
        if not 16 <= n <= _GREETING_MAX:
            raise RuntimeError(f"scheduler {address}: not a Dask scheduler (its first answer "
                               f"announces {n} bytes)")
        body = _recv(sock, n, address, timeout_s)
    finally:
        sock.close()
    if b"pickle-protocol" not in body:
        raise RuntimeError(f"scheduler {address}: not a Dask scheduler (no handshake in its answer)")
    return address


def _recv(sock, n: int, address: str, timeout_s: float) -> bytes:
    out = b""
    while len(out) < n:
        try:
            b = sock.recv(n - len(out))
        except socket.timeout:
            raise RuntimeError(f"scheduler {address}: connected, but no answer within "
                               f"{timeout_s:g} s (not a Dask scheduler?)") from None
        except OSError as exc:
            raise RuntimeError(f"scheduler {address}: {exc.strerror or exc}") from None
        if not b:
            raise RuntimeError(f"scheduler {address}: closed the connection before answering "
                               "(not a Dask scheduler?)")
        out += b
    return out
