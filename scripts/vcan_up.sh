#!/usr/bin/env bash
# Bring up the SocketCAN virtual bus vcan0 (Linux, needs root and a kernel with vcan).
# Usage: sudo scripts/vcan_up.sh [IFACE]      (default IFACE: vcan0)
set -euo pipefail
iface="${1:-vcan0}"
if [[ ! -e /proc/net/can ]] && ! modprobe -n vcan 2>/dev/null; then
    echo "error: this kernel has no SocketCAN/vcan support" >&2
    exit 1
fi
modprobe vcan
if ! ip link show dev "$iface" >/dev/null 2>&1; then
    ip link add dev "$iface" type vcan
fi
ip link set up "$iface"
ip -details link show dev "$iface"
