"""The driver's node filter (`hal.can_bus.CanBusConfig.node_filter`): kernel-side on
SocketCAN only (python-can `can_filters`), where it drops other nodes' frames before they
reach Python; vcan0 where the kernel has it (this machine's has no CAN: skipped, the
virtual bus covers the driver's own other-node handling)."""
from __future__ import annotations

import os

import pytest

from hal.can_bus import CanBusConfig
from hal.can_codec import default_codec


def test_filter_only_on_socketcan_and_matches_the_node_bits():
    f = CanBusConfig(interface="socketcan", channel="can0", node_filter=5).can_filters()
    assert f == [{"can_id": 5 << 5, "can_mask": 0x7E0, "extended": False}]
    codec = default_codec()
    for node in range(64):
        for name in ("Heartbeat", "Get_Encoder_Estimates", "Get_Temperature"):
            arb = codec.arbitration_id(node, name)
            assert ((arb & f[0]["can_mask"]) == f[0]["can_id"]) == (node == 5)
    # slcan / virtual: python-can would filter in Python and drop the adapter's status frames
    assert CanBusConfig(interface="slcan", channel="socket://127.0.0.1:1", node_filter=5).can_filters() is None
    assert CanBusConfig(interface="virtual", node_filter=5).can_filters() is None
    assert CanBusConfig(interface="socketcan", channel="can0").can_filters() is None
    with pytest.raises(ValueError, match="node_filter"):
        CanBusConfig(node_filter=64)


@pytest.mark.skipif(not os.path.exists("/sys/class/net/vcan0"),
                    reason="SocketCAN vcan0 absent (run scripts/vcan_up.sh: modprobe vcan, ip link add vcan0)")
def test_vcan_kernel_filter_delivers_only_the_drives_node():
    import time

    import can

    from hal.can_bus import CanLink
    codec = default_codec()
    link = CanLink.open(CanBusConfig(interface="socketcan", channel="vcan0", node_filter=3))
    peer = can.Bus(interface="socketcan", channel="vcan0")
    try:
        for node in (1, 3, 7, 3):
            peer.send(codec.encode_message(node, "Get_Encoder_Estimates", {"Pos_Estimate": 1.0, "Vel_Estimate": 0.0}))
        time.sleep(0.05)
        got = [codec.decode_message(m).node_id for m in link.drain()]
    finally:
        peer.shutdown()
        link.close()
    assert got == [3, 3]
