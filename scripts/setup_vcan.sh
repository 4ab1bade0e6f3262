#!/usr/bin/env bash
# Create the virtual CAN interface vcan0 (needs root and a kernel with the vcan module), so that
# `minitaur-hil emulate --can socketcan:vcan0` and a robot file with spec "socketcan:vcan0" can talk
# across processes exactly as they would on can0.
set -euo pipefail
name="${1:-vcan0}"
modprobe vcan 2>/dev/null || { echo "this kernel has no vcan module: use the socketcand transport (minitaur-hil emulate prints it)" >&2; exit 1; }
ip link show "$name" >/dev/null 2>&1 || ip link add dev "$name" type vcan
ip link set up "$name"
ip -details link show "$name"
