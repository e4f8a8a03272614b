# kneectl configuration: the one file for the daemon, the simulator and `kneectl simulate`.
# Units are in the key names. Every key is required; unknown keys are refused.
# Why each value is what it is: docs/controller.md (controller, trajectory, plant) and
# ../shared/design/BRIEF.md (bus, limits).

model:                          # what the controller knows of the link (paper 5.1, eq. 19)
  link_mass_kg: 1.2871          # m_k
  link_inertia_kgm2: 1.0        # I_ky
  link_com_distance_m: 0.503    # L_kc
  gravity_mps2: 9.81
  nominal_inertia_fraction: 0.3 # M̂_r = 0.3 M_r (paper 5.1)
  nominal_gravity_fraction: 0.4 # Ĝ_r = 0.4 G_r (paper 5.1)

controller:                     # eqs. 22, 23, 27, 29; why each value: docs/controller.md §5
  c1_per_s: 20.0                # c2 > c1 (J - M̂), or the network cannot learn (checked)
  c2_nms_per_rad: 80.0
  tau2_s: 0.002
  adaptation_gain: 24000.0      # Γ (the paper's 0.01 does not adapt in SI units: see docs)
  sigma_modification: 0.0       # θ: no leakage; the projection below bounds Ŵ instead
  weight_limit_nm: 60.0         # projection of every weight onto [-60, 60]: |f̂| ≤ 60 N·m
  freeze_adaptation_when_saturated: true   # (and while the slew limit acts)
  torque_slew_nm_per_ms: 5.0    # the torque changes at most this much per millisecond
  virtual_acceleration_max_rad_s2: 30.0    # rate limit of the eq. 23 filter
  rbf:                          # eq. 28: normalised Gaussians, angle × velocity × ẍ1d grid
    enabled: true
    angle_centres_deg: {start: -10.0, stop: 70.0, count: 17}
    velocity_centres_dps: {start: -250.0, stop: 250.0, count: 11}
    acceleration_centres_rad_s2: {start: -30.0, stop: 30.0, count: 7}
    angle_width_deg: 5.0
    velocity_width_dps: 50.0
    acceleration_width_rad_s2: 7.0

trajectory:
  gait:
    reference_speed_kph: 1.0    # paper 5.1: 1 km/h ...
    reference_cycle_s: 2.8      # ... gives a 2.8 s gait cycle
    cycle_speed_exponent: 0.548 # T = 2.8 s · v^-0.548: 1.14 s at 5.15 km/h (natural cadence)
    min_angle_deg: 0.0          # paper section 2: 0-60° range of motion
    max_angle_deg: 60.0
    harmonics: 8
    max_speed_kph: 1.35         # no gait faster than this, whoever wears it: 1.35 km/h peaks
                                # at 159 °/s, inside 0.8 × velocity_max_dps = 160 °/s (BRIEF §4;
                                # 1.37 km/h would not be); and ...
    limit_fraction: 0.8         # ... none whose predicted peak torque or knee speed passes
                                # 0.8 of limits.torque_max_nm / velocity_max_dps (wearer below)
  jog:
    default_speed_dps: 30.0
    max_speed_dps: 90.0

wearer:                         # who wears it: every gait is checked against this leg before
  worn: true                    # it starts (false: the exoskeleton alone, on the bench)
  height_m: 1.75                # subject A of paper Table 1; shank and foot from Winter's
  mass_kg: 75.0                 # table (kneectl/anthropometry.py)

limits:                         # BRIEF §4
  angle_min_deg: -5.0
  angle_max_deg: 65.0
  soft_angle_min_deg: 0.0
  soft_angle_max_deg: 60.0
  velocity_max_dps: 200.0
  torque_max_nm: 60.0
  encoder_disagreement_deg: 3.0
  encoder_disagreement_cycles: 2 # in a row; the first is held (docs/daemon.md)
  pdo_missing_cycles: 3
  heartbeat_lost_periods: 3
  tracking_error_deg: 10.0
  overruns_in_row: 5
  held_cycles_max: 3            # torque held (no fresh angle/velocity, or a disagreeing pair)
  window_cycles: 50             # N of M: a 50 ms window (docs/daemon.md says why) in which
  pdo_missing_in_window_max: 10 # more than 10 cycles without a drive (or sensor) PDO,
  encoder_disagreement_in_window_max: 5  # more than 5 disagreeing pairs,
  held_in_window_max: 10        # or more than 10 held torque cycles fault
  torque_following_band_nm: 5.0 # 0x6077 this far off the torque sent two periods before,
  torque_following_cycles: 5    # 5 SYNCs in a row: the drive does not do what it is told
  torque_reversal_fraction: 0.5 # a reversal: the torque from beyond +30 N·m to beyond -30;
  torque_reversals_in_window_max: 4  # more than 4 in window_cycles: an oscillation (≥ 40 Hz)

loop:
  period_s: 0.001

bus:                            # BRIEF §3
  interface: udp_multicast      # socketcan on the exoskeleton (channel can0)
  channel: 239.74.163.1
  bitrate: 1000000              # as can0 is set (systemd/80-can0.network): the wire time of frames
  drive_node_id: 1
  sensor_node_id: 2
  master_node_id: 0x7F
  heartbeat_period_ms: 10

drive:                          # EPOS4 axis: maxon EC 90 flat through the knee reducer
  motor_rated_torque_nm: 0.444  # 0x6076
  max_torque_permille: 3200     # 0x6072: 60.4 N·m at the joint
  gear_ratio: 50.0
  gear_efficiency: 0.85
  encoder_counts_per_turn: 4096 # motor shaft, after quadrature
  motor_rotor_inertia_kgm2: 0.000306

sensor:                         # CiA 406 joint angle sensor
  resolution_counts_per_turn: 65536   # 0x6001
  mounting_offset_deg: 0.0
  noise_deg: 0.0

plant:                          # the true physics (simulation and firmware_sim only)
  link_mass_kg: 1.2871
  link_inertia_kgm2: 1.0
  link_com_distance_m: 0.503
  viscous_friction_nms_per_rad: 0.5
  coulomb_friction_nm: 0.8
  end_stop_min_deg: -10.0
  end_stop_max_deg: 120.0
  end_stop_stiffness_nm_per_rad: 500.0
  end_stop_damping_nms_per_rad: 20.0
  knee_passive_stiffness_nm_per_rad: 2.0
  knee_passive_damping_nms_per_rad: 0.3
  knee_passive_rest_angle_deg: 0.0
  include_reflected_motor_inertia: true
  subject: none
  subjects:                     # paper Table 1
    A: {height_m: 1.75, mass_kg: 75.0}
    B: {height_m: 1.83, mass_kg: 87.0}
    C: {height_m: 1.85, mass_kg: 70.0}

simulator:                      # firmware-sim (docs/firmware_sim.md)
  physics_step_s: 0.0001        # RK4 sub-step of the leg between SYNCs, paced by the wall clock
  idle_tick_s: 0.002            # physics and drive tick when no SYNC comes in between
  sync_lost_periods: 5          # no SYNC for 5 expected periods: the drive's torque goes to 0
  master_heartbeat_timeout_ms: 100  # 0x1016 at boot: the drive faults (EMCY 0x8130) without
                                    # the master's heartbeat this long; 0 = off
  initial_angle_deg: 0.0
  monitor_period_s: 0.2         # firmware-sim --monitor refresh (5 Hz)

simulation:                     # kneectl simulate
  substeps_per_period: 10       # RK4 at 10 kHz under the 1 kHz controller
  initial_angle_deg: 0.0
  cycles: 10
  speed_kph: 1.0

daemon:                         # kneectl run (docs/daemon.md)
  socket_path: /run/kneectl/control.sock
  socket_mode: "0660"
  socket_group: ""              # "" keeps the daemon's group (systemd: the unit's Group=)
  telemetry_dir: /var/lib/kneectl/telemetry
  state_dir: /var/lib/kneectl   # the fault latch and the torque marker (the unit's StateDirectory)
  telemetry_ring_s: 10.0        # samples the writer may fall behind before one is dropped
  realtime_priority: 80         # SCHED_FIFO for the cycle thread where permitted
  require_realtime: true        # no SCHED_FIFO or no mlockall: refuse to start (BRIEF §4)
  cpu: -1                       # pin the cycle thread to this CPU; -1: leave it to the kernel
  rx_window_s: 0.0008           # after SYNC, wait this long for the cycle's TPDOs
  state_timeout_s: 0.5          # the drive must follow a CiA 402 command within this
  stop_duration_s: 0.6          # `stop` (and SIGTERM in a motion): the run-out to a hold
  standstill_dps: 2.0           # a quick stop takes the torque off below this (or after
                                # state_timeout_s): the leg is not dropped while it moves
  fault_torque_free_s: 0.01     # after a fault's torque off, a drive still not torque-free
                                # loses the master heartbeat (its consumer then stops it
                                # 50 ms after the last) and is sent NMT stop
  boot_timeout_s: 5.0
  sdo_timeout_s: 0.5
  drive_heartbeat_ms: 10        # 0x1017 on the drive: lost after limits.heartbeat_lost_periods
  sensor_heartbeat_ms: 10
  drive_heartbeat_consumer_ms: 50   # 0x1016: the drive faults 50 ms after the master is gone
  quick_stop_option_code: 2     # 0x605A: quick stop ramp, then SWITCH ON DISABLED
  gait_approach_speed_dps: 20.0 # the jog to the gait's start angle
  max_gait_cycles: 1000
  watchdog_stale_s: 0.05

telemetry:                      # one file and sidecar per trial (docs/trials.md)
  max_total_mb: 2000            # the telemetry directory: the oldest trials go first
  subject: ""                   # the wearer's label, written into each trial's sidecar
