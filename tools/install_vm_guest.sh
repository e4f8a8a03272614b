#!/bin/bash
# The guest half of tools/install-vm: runs as root inside the VM, under systemd, once the
# system is up. $1: the share (the release, bench.yaml; results go to out/). Prints PASS or
# FAIL for each check and `TIME name seconds` for each timing; exit 0 when all passed.
set -u
share="$1"
rel="$share/release"
out="$share/out"
fails=0
PY=/opt/kneectl/venv/bin/python

now() { date +%s.%N; }
since() { python3 -c "import sys, time; print(time.time() - float(sys.argv[1]))" "$1"; }
check() {  # check NAME COMMAND...
    local name="$1"
    shift
    if "$@" >> "$out/checks.log" 2>&1; then echo "PASS $name"; else echo "FAIL $name"; fails=$((fails + 1)); fi
}
timing() { printf 'TIME %s %.3f\n' "$1" "$2"; }
ready_s() {  # systemd's own clock: main process started → READY=1 (active)
    local start active
    start=$(systemctl show -p ExecMainStartTimestampMonotonic --value kneectl)
    active=$(systemctl show -p ActiveEnterTimestampMonotonic --value kneectl)
    python3 -c "print(($active - $start) / 1e6)"
}
wait_for() {  # wait_for SECONDS COMMAND...: until COMMAND succeeds
    local end=$(( $(date +%s) + $1 ))
    shift
    until "$@" > /dev/null 2>&1; do
        [ "$(date +%s)" -ge "$end" ] && return 1
        sleep 0.5
    done
}
state_is() { [ "$(runuser -u therapist -- kneectl status --json | python3 -c 'import json,sys; print(json.load(sys.stdin)["state"])')" = "$1" ]; }
heartbeat_on_can0() {  # the simulated drive's heartbeat (0x701) is on the bus
    "$PY" -c "
import can, sys
bus = can.Bus(interface='socketcan', channel='can0')
try:
    msg = bus.recv(float(sys.argv[1]))
    while msg is not None and msg.arbitration_id != 0x701:
        msg = bus.recv(float(sys.argv[1]))
    sys.exit(0 if msg is not None else 1)
finally:
    bus.shutdown()
" "$1"
}

echo "== $(uname -sr), $(systemctl --version | head -1), $(python3 --version)"
echo "== tools/install (the release, offline)"
t=$(now)
check "tools/install" "$rel/tools/install"
timing install "$(since "$t")"
cat "$out/checks.log" | grep '^install:' | tail -40
check "user and group kneectl" id kneectl
check "unit known to systemd" systemctl cat kneectl.service
check "enabled at boot" systemctl is-enabled kneectl.service
check "numba cache warmed" test -n "$(find /var/cache/kneectl/numba -name '*.nbi' -print -quit)"
du -sk /var/cache/kneectl/numba | awk '{printf "TIME numba_cache_mb %.3f\n", $1/1024}'
# the cycle built ahead of time where the guest has a toolchain (the image has one)
toolchain() { command -v cc && command -v c++; } > /dev/null 2>&1
if toolchain; then
    check "the cycle built ahead of time" \
        sh -c "find /var/cache/kneectl/numba -path '*/aot/*' -name 'kneectl_cycle*.so' | grep -q ."
else
    check "no toolchain: the ahead-of-time build skipped, and said so" \
        grep -q "no C.* compiler here" "$out/checks.log"
fi
# a therapist who runs the exoskeleton (in the group kneectl) and a user who is not
check "users therapist (group kneectl) and visitor" sh -c \
    "useradd -M -s /usr/sbin/nologin -G kneectl therapist && useradd -M -s /usr/sbin/nologin visitor"

echo "== can0: a vcan, brought up by systemd-networkd from 80-can0.network"
modprobe vcan
ip link add dev can0 type vcan
systemctl start systemd-networkd
check "can0 up (networkd)" wait_for 30 sh -c "ip -br link show can0 | grep -qw UP"
check "80-can0.link applied (qlen 10)" sh -c "ip link show can0 | grep -q 'qlen 10'"
ip -d link show can0

echo "== the bench profile (50 ms, tolerant), then tools/install again"
cp "$share/bench.yaml" /etc/kneectl/kneectl.yaml
"$rel/tools/install" --no-warm > "$out/install-again.log" 2>&1
check "install again" grep -q "edited here, kept" "$out/install-again.log"
check "edited config kept" cmp "$share/bench.yaml" /etc/kneectl/kneectl.yaml
check "new default beside it" test -f /etc/kneectl/kneectl.yaml.dist

echo "== firmware-sim on can0 (from the installed venv)"
t=$(now)
systemd-run --unit=firmware-sim --setenv=NUMBA_CACHE_DIR=/var/cache/firmware-sim \
    /opt/kneectl/venv/bin/firmware-sim --bus socketcan:can0 --config /etc/kneectl/kneectl.yaml
# its cycle compiles first, cold, under UML: 12-51 s on the machine of 2026-12-15, over 300 s
# on the 2-vCPU EPYC of 2026-12-24 (its native compile there 90-100 s)
check "firmware-sim heartbeat on can0" wait_for 900 heartbeat_on_can0 2
timing firmware_sim_up "$(since "$t")"
systemctl is-active --quiet firmware-sim || journalctl -u firmware-sim --no-pager | tail -20

echo "== systemctl start kneectl (numba cache warmed by the installer)"
t=$(now)
check "systemctl start kneectl (READY)" systemctl start kneectl
timing start_warm_systemctl "$(since "$t")"
timing ready_warm "$(ready_s)"
check "active" systemctl is-active kneectl
check "status as a member of kneectl: READY" state_is READY
if toolchain; then
    check "the service runs the cycle built ahead of time" sh -c \
        "runuser -u therapist -- kneectl status --json | grep -q '\"cycle_build\": \"ahead-of-time\"'"
fi
runuser -u therapist -- kneectl status
check "status as another user: refused" sh -c "! runuser -u visitor -- kneectl status 2> $out/visitor.txt"
check "refusal says why" grep -q "not allowed to use the control socket" "$out/visitor.txt"
cat "$out/visitor.txt"
pid=$(systemctl show -p MainPID --value kneectl)
grep -E "VmRSS|VmLck|RssAnon|RssFile" "/proc/$pid/status"
awk '/VmRSS/ {printf "TIME rss_mb %.3f\n", $2/1024}' "/proc/$pid/status"
echo "== systemd-analyze security kneectl"
systemd-analyze security kneectl > "$out/security.txt" 2>&1
tail -1 "$out/security.txt"
check "security exposure reported" grep -q "Overall exposure level" "$out/security.txt"

echo "== systemctl stop kneectl"
t=$(now)
check "systemctl stop" systemctl stop kneectl
timing stop "$(since "$t")"
check "ended cleanly (exit 0)" test "$(systemctl show -p ExecMainStatus --value kneectl)" = 0
check "stopped logged" sh -c "journalctl -u kneectl -o cat | grep -q '\"event\": \"stopped\"'"

echo "== first boot: systemctl start kneectl with an empty numba cache"
rm -rf /var/cache/kneectl/numba
t=$(now)
check "systemctl start kneectl, cold (READY)" systemctl start kneectl
timing start_cold_systemctl "$(since "$t")"
timing ready_cold "$(ready_s)"

echo "== a fault: the simulated nodes go away"
systemctl stop firmware-sim
check "FAULT" wait_for 60 state_is FAULT
runuser -u therapist -- kneectl status
check "the fault in the journal with priority 3" sh -c \
    "journalctl -u kneectl -p 3..3 -o cat | grep -q '\"event\": \"fault\"'"
check "READY logged with priority 6" sh -c "journalctl -u kneectl -p 6..6 -o cat | grep -q '\"event\": \"ready\"'"
journalctl -u kneectl -p 3..3 -o cat | head -3
check "systemctl stop in FAULT" systemctl stop kneectl
check "ended cleanly in FAULT (exit 0)" test "$(systemctl show -p ExecMainStatus --value kneectl)" = 0
journalctl -u kneectl -o json > "$out/journal.json"
journalctl -u kneectl -o short-monotonic > "$out/journal.txt"

echo "== tools/install --uninstall"
mkdir -p /var/lib/kneectl && touch /var/lib/kneectl/fault-latch.json  # issue 13's file
check "uninstall" "$rel/tools/install" --uninstall
check "configs kept" test -f /etc/kneectl/kneectl.yaml
check "telemetry kept" test -n "$(ls /var/lib/kneectl/telemetry/)"
check "fault latch kept" test -f /var/lib/kneectl/fault-latch.json
check "program removed" test ! -e /opt/kneectl
check "unit removed" sh -c "! systemctl cat kneectl.service"
echo "== $fails failed"
exit $(( fails > 0 ))
