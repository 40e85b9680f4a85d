# Register map for function 23 (connection.use_fc23: true): bench_modbus.yaml with its signals mirrored
# into holding registers from 16 on (a PLC that copies its inputs there), so one
# read/write-multiple-registers transaction per poll writes the valve and reads the signals.
# Generated, do not edit: .venv/bin/python -m ehs_ros.backends.register_map --fc23 --map bench_modbus.yaml
# (bench_modbus_fc23.yaml of msgs_config/: .venv/bin/python -m ehs_ros.backends.register_map --write).
# Every key is documented in bench_modbus.yaml.
connection:
  host: 127.0.0.1
  port: 5020
  device_id: 1
  timeout_s: 0.05
  poll_rate_hz: 500
  stale_after_s: 0.02
  reconnect_min_s: 0.05
  reconnect_max_s: 2.0
  connect_timeout_s: 1.0
  velocity_filter_s: 0.005
  use_fc23: true
defaults:
  byte_order: big
  word_order: big
signals:
  position:
    table: holding
    address: 16
    type: int32
    scale: 1.0e-06
    offset: -0.25
    raw_min: 0
    raw_max: 500000
    unit: m
  velocity:
    table: holding
    address: 18
    type: float32
    unit: m/s
  pressure_a:
    table: holding
    address: 20
    type: int16
    scale: 904.2245370370371
    offset: 0.0
    raw_min: -346
    raw_max: 28512
    unit: Pa
    accuracy: 125000.0
  pressure_b:
    table: holding
    address: 21
    type: int16
    scale: 904.2245370370371
    offset: 0.0
    raw_min: -346
    raw_max: 28512
    unit: Pa
    accuracy: 125000.0
  status:
    table: holding
    address: 22
    type: uint16
status_bits:
  ready:
    bit: 0
    meaning: not_ready
    when: clear
  fault:
    bit: 1
    meaning: fault
  watchdog:
    bit: 2
    meaning: not_ready
  estop:
    bit: 3
    meaning: estop
commands:
  valve:
    table: holding
    address: 0
    type: int16
    scale: 0.0036168981481481486
    offset: 0.0
    raw_min: -27648
    raw_max: 27648
    unit: V
  enable:
    table: holding
    address: 1
    type: uint16
enable_values:
  enabled: 1
  disabled: 0
plausibility:
  position:
    frozen_after_s: 0.0
    spike_threshold: 0.002
    max_rate: 3.0
  velocity:
    frozen_after_s: 0.0
    spike_threshold: 0.0
    max_rate: 0.0
  pressure_a:
    frozen_after_s: 0.25
    spike_threshold: 1000000.0
    max_rate: 6000000000.0
  pressure_b:
    frozen_after_s: 0.25
    spike_threshold: 1000000.0
    max_rate: 6000000000.0
virtual_bench:
  plant_file: plant_table1.yaml
  max_substep_s: 1.0e-05
  tick_hz: 1000
  watchdog_s: 0.1
  control_port: 0
  sensor_noise_counts: 1.0
