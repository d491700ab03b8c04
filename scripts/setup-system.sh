#!/usr/bin/env bash
# The Debian packages cellrt needs beyond Python: graphviz (the state diagram).
# Installs only what is missing; needs root (CI and our machines run as root).
set -euo pipefail
need=()
command -v dot >/dev/null 2>&1 || need+=(graphviz)
command -v chromium >/dev/null 2>&1 || need+=(chromium)
# pyvicon-datastream (the [cell] extra) is built from source against Debian's Boost: scripts/build-pyvicon.sh.
for pkg in libboost-system1.81-dev libboost-thread1.81-dev libboost-filesystem1.81-dev; do
  dpkg -s "$pkg" >/dev/null 2>&1 || need+=("$pkg")
done
command -v cmake >/dev/null 2>&1 || need+=(cmake)
command -v g++ >/dev/null 2>&1 || need+=(g++)
command -v ip >/dev/null 2>&1 || need+=(iproute2)
command -v nft >/dev/null 2>&1 || need+=(nftables)  # packet loss for tests/faults/test_fault_network.py (no netem here)
if [ ${#need[@]} -gt 0 ]; then
  if [ "$(id -u)" -ne 0 ]; then
    echo "setup-system: please install: ${need[*]} (apt-get install ${need[*]})" >&2
    exit 1
  fi
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}" >/dev/null
fi
# The [cell] extra's pyvicon-datastream has no wheel on PyPI and its own build downloads Boost:
# build the wheel offline into .wheels/ (kept if already there); pip install --find-links .wheels uses it.
bash "$(dirname "$0")/build-pyvicon.sh"
