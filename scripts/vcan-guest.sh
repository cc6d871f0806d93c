#!/usr/bin/env bash
# Runs INSIDE the virtme-ng guest started by scripts/vcan-vm. Not meant to be
# called by hand.
#
#   vcan-guest.sh REPO_ROOT RESULTS_DIR
#
# RESULTS_DIR is the host folder shared read-write with the guest (--rwdir);
# everything else of the host filesystem is read-only here. scripts/vcan-vm
# leaves two files for us in RESULTS_DIR/.vcan-vm/:
#   argv  the command to run, NUL-separated
#   env   `export NAME=value` lines (shell-quoted) to source
# and we leave, in RESULTS_DIR:
#   guest.log  stdout+stderr of the command
#   rc         its exit code (written last, atomically: its presence means the
#              guest got to the end)
#   .vcan-vm/timing  uptime at start, command start/end (seconds since boot)
set -uo pipefail

REPO_ROOT="${1:?usage: vcan-guest.sh REPO_ROOT RESULTS_DIR}"
RESULTS="${2:?usage: vcan-guest.sh REPO_ROOT RESULTS_DIR}"
META="$RESULTS/.vcan-vm"

say() { echo "vcan-guest: $*" >&2; }
uptime_s() { cut -d' ' -f1 /proc/uptime; }

finish() {  # finish RC [MESSAGE]
    local rc="$1"
    shift
    (($#)) && say "$*"
    echo "end $(uptime_s)" >>"$META/timing"
    echo "$rc" >"$RESULTS/rc.tmp" && mv -f "$RESULTS/rc.tmp" "$RESULTS/rc"
    sync
    exit "$rc"
}

echo "boot $(uptime_s)" >"$META/timing"

# --- the bus ------------------------------------------------------------------
# Kernel modules come from the host's /lib/modules/<ver> (linux-image-amd64),
# which virtme-ng links into the guest; `modprobe vcan` pulls in can-dev too.
if ! modprobe vcan; then
    finish 90 "modprobe vcan failed (kernel $(uname -r)); is /lib/modules/$(uname -r) there? (linux-image-amd64)"
fi
modprobe can-raw 2>/dev/null || true   # normally autoloaded by socket(AF_CAN)
if ! ip link show vcan0 >/dev/null 2>&1; then
    ip link add dev vcan0 type vcan || finish 91 "ip link add vcan0 failed"
fi
# txqueuelen: the vcan default of 1000 is fine; 100 Hz x a few frames never fills it.
# MTU 72 (CANFD_MTU): the contract's frames are 16-byte CAN FD frames.
ip link set vcan0 mtu 72 || finish 92 "ip link set vcan0 mtu 72 (CAN FD) failed"
ip link set up vcan0 || finish 92 "ip link set up vcan0 failed"

# --- environment for the command ----------------------------------------------
# shellcheck disable=SC1091
[[ -f "$META/env" ]] && source "$META/env"
export VCAN_RESULTS="$RESULTS"
export TURBOJET_BUS="${TURBOJET_BUS:-socketcan:vcan0}"
export TURBOJET_IN_VM=1
# The host fs is read-only in the guest: no .pyc files, no caches in $HOME.
export PYTHONDONTWRITEBYTECODE=1
export PYTHONUNBUFFERED=1
mkdir -p /tmp/vcan-home
export HOME=/tmp/vcan-home
export XDG_CACHE_HOME=/tmp/vcan-home/.cache
export MPLCONFIGDIR=/tmp/vcan-home/.mpl
export MPLBACKEND=Agg
# pytest's cache provider would try to write .pytest_cache into the repo.
export PYTEST_ADDOPTS="${PYTEST_ADDOPTS:+$PYTEST_ADDOPTS }-p no:cacheprovider"

mapfile -d '' -t ARGV <"$META/argv"
((${#ARGV[@]})) || finish 93 "no command given"

cd "$REPO_ROOT" || finish 94 "cannot cd to $REPO_ROOT"

say "vcan0 up on $(uname -r) at t=$(uptime_s)s; running: ${ARGV[*]}"
echo "cmd $(uptime_s)" >>"$META/timing"
"${ARGV[@]}" </dev/null 2>&1 | tee "$RESULTS/guest.log"
rc="${PIPESTATUS[0]}"
say "command exited $rc at t=$(uptime_s)s"
finish "$rc"
