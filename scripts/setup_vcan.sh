#!/usr/bin/env bash
# Bring up a virtual SocketCAN interface for SIL runs: scripts/setup_vcan.sh [NAME] (default vcan0).
# Needs root (or sudo) and a kernel with the vcan module; most desktop and CI Linux kernels have it.
set -euo pipefail
name="${1:-vcan0}"
sudo_cmd=""
[ "$(id -u)" -eq 0 ] || sudo_cmd="sudo"
if ! $sudo_cmd modprobe vcan 2>/dev/null; then
    echo "error: cannot load the vcan kernel module (no SocketCAN in this kernel?)." >&2
    echo "       Without SocketCAN use the default udp_multicast bus, or scripts/vcan_vm.sh." >&2
    exit 1
fi
if ! ip link show "$name" >/dev/null 2>&1; then
    $sudo_cmd ip link add dev "$name" type vcan
fi
$sudo_cmd ip link set up "$name"
ip -details link show "$name"
echo "ok: $name is up; run: abs-bench sil --interface socketcan --channel $name"
