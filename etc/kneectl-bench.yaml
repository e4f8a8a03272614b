# The bench profile: etc/kneectl.yaml with the tolerances of a machine without a real-time
# kernel (a shared VM, CI, a laptop). `kneectl demo`, the integration tests and the tools run
# the daemon and firmware-sim with it; by hand, on such a machine (README):
#
#   firmware-sim --config etc/kneectl-bench.yaml --bus udp_multicast:239.1.2.3 --monitor
#   kneectl run --config etc/kneectl-bench.yaml --bus udp_multicast:239.1.2.3 \
#       --socket /tmp/kneectl.sock --telemetry-dir out/telemetry --state-dir out/state
#
# Only the keys below differ from etc/kneectl.yaml, which keeps the exoskeleton's values;
# every other value is read from it (`extends`), so the two cannot drift apart, and a key
# that etc/kneectl.yaml does not have is refused. Measured on this VM (docs/benchmarks.md):
# the hypervisor stops even a SCHED_FIFO thread for up to 5-20 ms in 30 s, the longest
# stalls seen were ~80 ms; the safety rows themselves are tested at the exoskeleton's values
# with injected faults (docs/reliability.md).
extends: kneectl.yaml

limits:
  pdo_missing_cycles: 25        # ride through a machine stall of 25 ms instead of 3
  overruns_in_row: 150          # 150 ms of stall < the drive's consumer time below
  heartbeat_lost_periods: 10    # 100 ms without a heartbeat instead of 30 ms
  held_cycles_max: 25           # the torque held through the same 25 ms stall
  window_cycles: 62             # the longest window (62 ms); in it, one such stall and
  pdo_missing_in_window_max: 45 # more ride through: udp_multicast's ~100-150 µs a frame
  held_in_window_max: 45        # comes on top of firmware_sim's wire time, and answers
                                # came past the 0.8 ms window in 31 of 62 cycles at load 1
                                # (CI, 2026-12-15: soak and READY), not on a real bus
  encoder_disagreement_in_window_max: 10  # an old TPDO after a stall disagrees for a cycle

daemon:
  require_realtime: false       # without a real-time kernel's rights: warn and run on
  drive_heartbeat_consumer_ms: 200  # the drive rides through what the daemon does (≤ 200 ms, BRIEF §4)
