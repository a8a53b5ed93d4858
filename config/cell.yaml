# The potato cell: one belt, two stereo camera modules, four 3-axis gantry tool stations
# along the belt (the paper's one-gantry layout is config/cell-one-gantry.yaml).
# Machine frame M (mm): X downstream along the belt, Y across, Z up, origin on the
# belt surface under the light barrier. Axis positions convert by machine = axis + offset_mm.
name: potato-cell-stations

# Four CAN buses, one python-can channel each: 12 axes, the belt, its encoder and the I/O
# module on one bus would load it 79 % at 4 ms (150 % at 2 ms), so each station's gantry
# has a bus of its own and the belt drive, encoder and I/O module share the first.
# Worst-case load (`controller bench bus`): at 4 ms can0 26 %, can1-can3 19 % each; the
# buses could carry 2 ms (51 %, 38 %), but the scan of twelve axes could not, in real time
# on a 2-core controller with sim_hw beside it (docs/benchmarks.md, "Tool stations").
# socketcan on can0../vcan0.. on a real controller; udp_multicast across processes inside
# a private network namespace only; virtual or lockstep inside one process.
buses:
  - {name: can0, interface: socketcan, channel: can0, bitrate: 1000000}
  - {name: can1, interface: socketcan, channel: can1, bitrate: 1000000}
  - {name: can2, interface: socketcan, channel: can2, bitrate: 1000000}
  - {name: can3, interface: socketcan, channel: can3, bitrate: 1000000}

cycle:
  period_us: 4000
  housekeeping_period_us: 100000
  watchdog_sensitivity: 5
  realtime:
    fifo_priority: 80
    cpu_affinity: [1]
    mlockall: true
    spin_us: 150

master:
  node_id: 127
  heartbeat_ms: 50          # master heartbeat; the drives stop on their own when it is lost
  slave_heartbeat_ms: 50    # producer time set on every slave
  consumer_factor: 3.0      # heartbeat consumer time = factor x producer time
  boot_timeout_s: 5.0
  sdo_timeout_s: 0.3
  tpdo_missing_cycles: 5     # cycles without a TPDO before the node is lost (10 ms at 2 ms)

nodes:
  - {name: axis_x, node_id: 1, role: axis, eds: config/eds/sim_axis.eds, bus: can0}
  - {name: axis_y, node_id: 2, role: axis, eds: config/eds/sim_axis.eds, bus: can0}
  - {name: axis_z, node_id: 3, role: axis, eds: config/eds/sim_axis.eds, bus: can0}
  - {name: axis_x2, node_id: 4, role: axis, eds: config/eds/sim_axis.eds, bus: can1}
  - {name: axis_y2, node_id: 5, role: axis, eds: config/eds/sim_axis.eds, bus: can1}
  - {name: axis_z2, node_id: 6, role: axis, eds: config/eds/sim_axis.eds, bus: can1}
  - {name: axis_x3, node_id: 7, role: axis, eds: config/eds/sim_axis.eds, bus: can2}
  - {name: axis_y3, node_id: 8, role: axis, eds: config/eds/sim_axis.eds, bus: can2}
  - {name: axis_z3, node_id: 9, role: axis, eds: config/eds/sim_axis.eds, bus: can2}
  - {name: axis_x4, node_id: 20, role: axis, eds: config/eds/sim_axis.eds, bus: can3}
  - {name: axis_y4, node_id: 21, role: axis, eds: config/eds/sim_axis.eds, bus: can3}
  - {name: axis_z4, node_id: 22, role: axis, eds: config/eds/sim_axis.eds, bus: can3}
  - {name: belt_drive, node_id: 10, role: belt_drive, eds: config/eds/sim_belt_drive.eds, bus: can0}
  - {name: belt_encoder, node_id: 11, role: encoder, eds: config/eds/sim_encoder.eds, bus: can0}
  - {name: io, node_id: 12, role: io, eds: config/eds/sim_io.eds, bus: can0}

axes:
  x:
    node: axis_x
    counts_per_mm: 1000
    min_mm: 0.0
    max_mm: 680.0
    offset_mm: 410.0
    max_velocity_mm_s: 1500
    max_acceleration_mm_s2: 20000
    max_jerk_mm_s3: 1000000
    quick_stop_deceleration_mm_s2: 30000
    following_error_window_mm: 5.0
    park_mm: 50.0
  y:
    node: axis_y
    counts_per_mm: 1000
    min_mm: 0.0
    max_mm: 300.0
    offset_mm: -150.0
    max_velocity_mm_s: 1500
    max_acceleration_mm_s2: 20000
    max_jerk_mm_s3: 1000000
    quick_stop_deceleration_mm_s2: 30000
    following_error_window_mm: 5.0
    park_mm: 150.0
  z:
    node: axis_z
    counts_per_mm: 1000
    min_mm: 2.0
    max_mm: 200.0
    offset_mm: 0.0
    max_velocity_mm_s: 1000
    max_acceleration_mm_s2: 15000
    max_jerk_mm_s3: 800000
    quick_stop_deceleration_mm_s2: 30000
    following_error_window_mm: 5.0
    park_mm: 120.0
  x2:
    node: axis_x2
    counts_per_mm: 1000
    min_mm: 0.0
    max_mm: 680.0
    offset_mm: 1110.0
    max_velocity_mm_s: 1500
    max_acceleration_mm_s2: 20000
    max_jerk_mm_s3: 1000000
    quick_stop_deceleration_mm_s2: 30000
    following_error_window_mm: 5.0
    park_mm: 50.0
  y2:
    node: axis_y2
    counts_per_mm: 1000
    min_mm: 0.0
    max_mm: 300.0
    offset_mm: -150.0
    max_velocity_mm_s: 1500
    max_acceleration_mm_s2: 20000
    max_jerk_mm_s3: 1000000
    quick_stop_deceleration_mm_s2: 30000
    following_error_window_mm: 5.0
    park_mm: 150.0
  z2:
    node: axis_z2
    counts_per_mm: 1000
    min_mm: 2.0
    max_mm: 200.0
    offset_mm: 0.0
    max_velocity_mm_s: 1000
    max_acceleration_mm_s2: 15000
    max_jerk_mm_s3: 800000
    quick_stop_deceleration_mm_s2: 30000
    following_error_window_mm: 5.0
    park_mm: 120.0
  x3:
    node: axis_x3
    counts_per_mm: 1000
    min_mm: 0.0
    max_mm: 680.0
    offset_mm: 1810.0
    max_velocity_mm_s: 1500
    max_acceleration_mm_s2: 20000
    max_jerk_mm_s3: 1000000
    quick_stop_deceleration_mm_s2: 30000
    following_error_window_mm: 5.0
    park_mm: 50.0
  y3:
    node: axis_y3
    counts_per_mm: 1000
    min_mm: 0.0
    max_mm: 300.0
    offset_mm: -150.0
    max_velocity_mm_s: 1500
    max_acceleration_mm_s2: 20000
    max_jerk_mm_s3: 1000000
    quick_stop_deceleration_mm_s2: 30000
    following_error_window_mm: 5.0
    park_mm: 150.0
  z3:
    node: axis_z3
    counts_per_mm: 1000
    min_mm: 2.0
    max_mm: 200.0
    offset_mm: 0.0
    max_velocity_mm_s: 1000
    max_acceleration_mm_s2: 15000
    max_jerk_mm_s3: 800000
    quick_stop_deceleration_mm_s2: 30000
    following_error_window_mm: 5.0
    park_mm: 120.0
  x4:
    node: axis_x4
    counts_per_mm: 1000
    min_mm: 0.0
    max_mm: 680.0
    offset_mm: 2510.0
    max_velocity_mm_s: 1500
    max_acceleration_mm_s2: 20000
    max_jerk_mm_s3: 1000000
    quick_stop_deceleration_mm_s2: 30000
    following_error_window_mm: 5.0
    park_mm: 50.0
  y4:
    node: axis_y4
    counts_per_mm: 1000
    min_mm: 0.0
    max_mm: 300.0
    offset_mm: -150.0
    max_velocity_mm_s: 1500
    max_acceleration_mm_s2: 20000
    max_jerk_mm_s3: 1000000
    quick_stop_deceleration_mm_s2: 30000
    following_error_window_mm: 5.0
    park_mm: 150.0
  z4:
    node: axis_z4
    counts_per_mm: 1000
    min_mm: 2.0
    max_mm: 200.0
    offset_mm: 0.0
    max_velocity_mm_s: 1000
    max_acceleration_mm_s2: 15000
    max_jerk_mm_s3: 800000
    quick_stop_deceleration_mm_s2: 30000
    following_error_window_mm: 5.0
    park_mm: 120.0

belt:
  drive: belt_drive
  encoder: belt_encoder
  encoder_counts_per_mm: 100    # CiA 406 position 0x6004, 32 bit, wraps
  drive_counts_per_mm: 10       # belt motor velocity units per mm of belt (0x60FF, 0x606C)
  max_speed_mm_s: 600
  acceleration_mm_s2: 1000
  max_encoder_step_mm: 5.0      # one cycle's travel beyond this is an encoder jump
  frozen_cycles: 25             # belt commanded to move but encoder still this many cycles
  drive_pdo_every_cycles: 10    # belt drive PDOs every n-th SYNC (keeps the bus load < 60 %)

layout:
  light_barrier_height_mm: 10.0
  camera_x_mm: 50.0
  window_start_x_mm: 450.0
  window_end_x_mm: 3150.0
  belt_width_mm: 300.0
  diverter_x_mm: 3260.0         # the reject gate, downstream of the last station (sorting.divert)

tool:
  radius_mm: 3.0
  safety_margin_mm: 2.0
  clearance_z_mm: 110.0

# Tool stations, upstream first: each a gantry on its own axes (keys of axes) with its
# working window in M and the I/O outputs of its water jet and spindle. Windows never
# overlap; each X travel reaches 40 mm beyond its window into the 100 mm gap to the
# next, never into another station's window or travel.
stations:
  - name: station_1
    axes: {x: x, y: y, z: z}
    window_start_x_mm: 450.0
    window_end_x_mm: 1050.0
    water_jet: 3
    spindle: 4
  - name: station_2
    axes: {x: x2, y: y2, z: z2}
    window_start_x_mm: 1150.0
    window_end_x_mm: 1750.0
    water_jet: 7
    spindle: 8
  - name: station_3
    axes: {x: x3, y: y3, z: z3}
    window_start_x_mm: 1850.0
    window_end_x_mm: 2450.0
    water_jet: 9
    spindle: 10
  - name: station_4
    axes: {x: x4, y: y4, z: z4}
    window_start_x_mm: 2550.0
    window_end_x_mm: 3150.0
    water_jet: 11
    spindle: 12

io:
  node: io
  inputs: {light_barrier: 0, estop_ok: 1, guard_closed: 2, light_barrier_active_high: true}
  # led: the camera modules' LEDs; raking_led: the raking LED bar upstream of them (on for
  # the LED exposure, off for the relief exposure).
  outputs:
    {camera_trigger: 0, laser: 1, led: 2, diverter: 5, raking_led: 6}   # heads: stations

cameras:
  calibration_file: config/calibration/sim_rig.yaml
  trigger_delay_us: 200
  # Per stereo module of the calibration: colour (BGR8) or mono (Mono8); default colour.
  module_kinds: [colour, colour]

vision:
  allow_models_outside: false   # recipes' model files must lie in config/models

ops:
  socket_path: /run/cell-controller/control.sock
  socket_group: ""
  records_path: /var/lib/cell-controller/production.sqlite
  records_queue: 10000
  metrics_port: 0
  bundle_dir: /var/lib/cell-controller/bundles
  lock_path: ""             # one controller per machine; "": controller.lock next to the socket
  request_deadline_s: 2.0   # a control request line must end this long after its first byte
