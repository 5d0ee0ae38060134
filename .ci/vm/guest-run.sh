#!/bin/sh
# The vcan VM's guest-side runner (busybox sh, in the chroot set up by .ci/vm/init).
#
# Stages, each timed into OUT/timings.txt and its output into OUT:
#   ready     vcan0 created, the stack's imports warm (boot-to-ready is measured up to here)
#   pytest    `python -m pytest -m socketcan` (the project's SocketCAN tests)  -> pytest.txt
#   scenario  README's user scenario: `caws launch --can socketcan:vcan0 --only vcu,sim`, real
#             `candump -L vcan0` while `caws twist 0.5 0.2 0.1 --for 4` drives, then `caws estop`,
#             and `candump vcan0 | python -m cantools decode dbc/caws.dbc` at the same time
#             -> candump.log, decoded.txt, launch.txt; then the independent frame check
#             -> candump_check.txt
# CAWS_VM_STAGES (kernel command line caws.stages=a,b) selects stages; default all.
# Exit status: 0 when every selected stage passed; the failures are listed in OUT/failures.txt.
set -u
OUT=$1
cd "$CHECKOUT" || exit 90
export PATH="$VENV/bin:/usr/sbin:/usr/bin:/sbin:/bin" HOME=/root LANG=C.UTF-8
export CAWS_STATE_DIR
CAWS_STATE_DIR=$(mktemp -d /tmp/caws-state.XXXXXX)   # a fresh latch store: `caws estop` latches
export TEST_SOCKETCAN=1      # a missing vcan0 fails the SocketCAN tests instead of skipping them
stages=${CAWS_VM_STAGES:-ready,calib,pytest,scenario}
for arg in $(cat /proc/cmdline); do case "$arg" in caws.stages=*) stages=${arg#caws.stages=} ;; caws.tsorder=*) CAWS_VM_TSORDER=${arg#caws.tsorder=} ;; esac; done
: > "$OUT/failures.txt"
: > "$OUT/timings.txt"
uptime_s() { cut -d' ' -f1 /proc/uptime; }
fail() { echo "$*" >> "$OUT/failures.txt"; echo "caws-vm: FAIL: $*"; }
has() { case ",$stages," in *",$1,"*) return 0 ;; esac; return 1; }
mark() { echo "  scenario: $1 at $(uptime_s) s" >> "$OUT/timings.txt"; }
stage_begin() { echo "caws-vm: stage $1 begins at $(uptime_s) s"; _t0=$(uptime_s); }
stage_end() {
  _t1=$(uptime_s)
  echo "$1 $(awk -v a="$_t0" -v b="$_t1" 'BEGIN{printf "%.1f", b-a}') s (ended at ${_t1} s after boot)" >> "$OUT/timings.txt"
  echo "caws-vm: stage $1 ended at ${_t1} s"
}
# wait_for SECONDS COMMAND...: poll a condition every 0.5 s
wait_for() {
  _n=$(( $1 * 2 )); shift
  while [ $_n -gt 0 ]; do "$@" && return 0; sleep 0.5; _n=$((_n - 1)); done
  return 1
}

echo "caws-vm: python $("$VENV/bin/python" -c 'import sys; print(sys.version.split()[0])'), nproc $(nproc)"
grep -m1 -E 'model name' /proc/cpuinfo
echo "caws-vm: clocksource $(cat /sys/devices/system/clocksource/clocksource0/current_clocksource) (available: $(cat /sys/devices/system/clocksource/clocksource0/available_clocksource))"
dmesg | grep -i -E 'clocksource|tsc' | tail -n 8
echo "caws-vm: cmdline $(cat /proc/cmdline)"
grep -H . /sys/devices/system/cpu/vulnerabilities/* 2>/dev/null | sed 's|.*/||'
/usr/sbin/ip link set lo up
/usr/sbin/ip link add dev vcan0 type vcan && /usr/sbin/ip link set up vcan0 || fail "ready: cannot create vcan0"
# One observer's candump log in stamp order. By default the kernel stamps a frame in netif_rx on
# the sending CPU, before it is queued to that CPU's backlog; with two senders (VCU, sim) on two
# CPUs a socket can then receive a frame stamped before the one it received last (measured here
# under TCG: up to 36.9 ms back). Steering vcan0's receive processing to one CPU (RPS) and
# stamping when that CPU processes the frame (net.core.netdev_tstamp_prequeue=0, the kernel's
# documented switch for this) make the stamps follow the delivery order. caws.tsorder=0 on the
# kernel command line (CAWS_VM_APPEND) leaves the kernel defaults, to see the difference.
if [ "${CAWS_VM_TSORDER:-1}" = 1 ]; then
  echo 0 > /proc/sys/net/core/netdev_tstamp_prequeue || fail "ready: cannot set netdev_tstamp_prequeue"
  echo 1 > /sys/class/net/vcan0/queues/rx-0/rps_cpus || fail "ready: cannot set vcan0's rps_cpus"
fi
/usr/sbin/ip -details link show vcan0; /usr/sbin/tc qdisc show dev vcan0

# CPU used so far by every thread of the stack's nodes (where an emulated guest's time goes):
# pid, thread name, user and system seconds, from /proc/PID/task/TID/stat (USER_HZ = 100).
thread_cpu() {
  for d in /proc/[0-9]*; do
    cmd=$(tr '\0' ' ' < "$d/cmdline" 2>/dev/null) || continue
    case "$cmd" in *" -m sim "*|*" -m vcu "*) ;; *) continue ;; esac
    p=${d#/proc/}
    echo "== $p $(echo "$cmd" | cut -c1-70) (uptime $(uptime_s) s)"
    for t in /proc/$p/task/*; do
      sed -E 's/^[0-9]+ \((.*)\) [A-Z] (.*)$/\1|\2/' "$t/stat" | awk -F'|' '{split($2, f, " "); printf "  %-16s user %7.2f s  sys %7.2f s\n", $1, f[11]/100, f[12]/100}'
    done
  done
}

if has ready; then
  stage_begin ready
  python -c 'import numpy, can, cantools, zenoh, bridge.can.bus, bridge.can.codec, vcu.core' \
    || fail "ready: the stack's imports failed"
  python -c 'from bridge.can.bus import socketcan_available as a; ok, why = a("vcan0"); print(why); raise SystemExit(0 if ok else 1)' \
    || fail "ready: socketcan_available(vcan0) is false"
  stage_end ready
  echo "boot-to-ready $(uptime_s) s" >> "$OUT/timings.txt"
fi

if has calib; then
  # How fast this guest is (figures for timings.txt; the host runs the same line in ~0.03 s and
  # ~0.002 s): pure Python, and reading the clock (every cycle of the VCU and the sim does).
  python -c 'import time
t0 = time.perf_counter(); sum(range(10**6)); t1 = time.perf_counter()
for _ in range(20000): time.monotonic()
t2 = time.perf_counter()
print(f"calib: sum(range(10**6)) {t1 - t0:.3f} s, 20000 x time.monotonic() {t2 - t1:.3f} s")' >> "$OUT/timings.txt"
fi

if has pytest; then
  stage_begin pytest
  # the files the host collected (.ci/vcan-vm): the same selection as `pytest -m socketcan` over
  # the whole suite, without the guest importing every test module
  files=$(cat "$OUT/pytest-files.txt" 2>/dev/null)
  [ -n "$files" ] || fail "pytest: no test files listed in pytest-files.txt"
  # shellcheck disable=SC2086
  python -m pytest -m socketcan -p no:cacheprovider -v -rA --durations=0 --timeout=600 $files > "$OUT/pytest.txt" 2>&1
  rc=$?
  tail -n 5 "$OUT/pytest.txt"
  [ $rc -eq 0 ] || fail "pytest -m socketcan exited $rc (see pytest.txt)"
  stage_end pytest
fi

if has demo; then
  # diagnosis only (not in the default stages): `caws demo` on the kernel bus, its whole output
  stage_begin demo
  (cd /tmp && timeout 900 caws demo --can socketcan:vcan0 --scenario short) > "$OUT/demo.txt" 2>&1
  echo "caws demo exited $?" >> "$OUT/demo.txt"
  tail -n 3 "$OUT/demo.txt"
  stage_end demo
fi

if has scenario; then
  stage_begin scenario
  log="$OUT/launch.txt"
  top -b -d 5 > "$OUT/top.txt" 2>&1 &   # who uses the guest's CPUs (diagnosis of overruns)
  tpid=$!
  setsid caws launch --can socketcan:vcan0 --only vcu,sim > "$log" 2>&1 &
  lpid=$!
  if wait_for 300 grep -q "caws launch: ready" "$log"; then
    mark "launch ready"
    candump -L vcan0 > "$OUT/candump.log" &
    cpid=$!
    # The decoder is niced: under emulation it would otherwise take a vCPU from the sim and the VCU
    # (it decodes ~450 frames/s); it catches up on what candump buffered once the drive is over.
    ( candump vcan0 & echo $! > /tmp/candump2.pid; wait ) | /usr/bin/nice -n 19 python -m cantools decode dbc/caws.dbc > "$OUT/decoded.txt" 2>&1 &
    dpid=$!
    sleep 1   # both sniffers attached before the first command (not an assertion)
    mark "twist starts"
    caws twist 0.5 0.2 0.1 --for 4 > "$OUT/twist.txt" 2>&1 || fail "scenario: caws twist exited $?"
    mark "twist done"
    # --wait 30: under software emulation the confirming VCU status can take longer than the
    # default 3 s to reach a freshly started tool (it returns as soon as the status confirms)
    caws estop --wait 30 > "$OUT/estop.txt" 2>&1 || fail "scenario: caws estop exited $?"
    mark "estop done"
    thread_cpu > "$OUT/threads.txt" 2>&1
    # let the ramp to zero reach the bus: wait until VCU_STATUS reports ESTOP (MODE=3) is decoded
    # on the log, bounded; the check below judges what was recorded
    wait_for 30 sh -c "grep -q '^ *([0-9.]*) vcan0 120#' '$OUT/candump.log'" || true
    sleep 2
    kill -INT $cpid "$(cat /tmp/candump2.pid)" 2>/dev/null
    wait $cpid 2>/dev/null
    mark "candump stopped"
    i=0; while kill -0 $dpid 2>/dev/null && [ $i -lt 240 ]; do sleep 0.5; i=$((i + 1)); done
    kill $dpid 2>/dev/null && mark "decoder stopped (had not caught up)" || mark "decoder caught up"
  else
    fail "scenario: caws launch not ready within 300 s (see launch.txt)"
  fi
  kill -INT -$lpid 2>/dev/null || kill -INT $lpid 2>/dev/null
  i=0; while kill -0 $lpid 2>/dev/null && [ $i -lt 60 ]; do sleep 0.5; i=$((i + 1)); done
  kill -KILL -$lpid 2>/dev/null
  wait $lpid 2>/dev/null
  kill $tpid 2>/dev/null
  grep -c -E "cycle overran|behind|mode FAULT" "$log" | sed 's/^/overrun, sim-behind and FAULT lines in launch.txt: /' >> "$OUT/timings.txt"
  stage_end scenario
  stage_begin check
  python "$CHECKOUT/.ci/vm/check_candump.py" "$OUT/candump.log" "$OUT/decoded.txt" > "$OUT/candump_check.txt" 2>&1 \
    || fail "candump check: $(tail -n 1 "$OUT/candump_check.txt")"
  cat "$OUT/candump_check.txt"
  stage_end check
fi
echo "total $(uptime_s) s after boot" >> "$OUT/timings.txt"
cat "$OUT/timings.txt"
[ -s "$OUT/failures.txt" ] && exit 1
exit 0
