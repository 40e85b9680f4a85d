# Modbus TCP register map of the hydraulic test bench: what the modbus plant backend
# (ehs_ros/backends/modbus.py) reads and writes, and what the virtual bench
# (`ehs-ros virtual-bench`, ehs_ros/virtual_bench.py) serves. Loaded and checked by
# ehs_ros/backends/register_map.py (unknown keys are refused).
#
# The bench modelled here: a PLC (or a Modbus TCP I/O coupler) with
#   - a magnetostrictive position transducer, 0..500 mm, read as int32 micrometres;
#   - two 4-20 mA pressure transducers, 0..25 MPa, on a 16-bit analog input card that maps
#     4..20 mA to 0..27648 counts (the usual S7 convention; 20.5 mA = 28512, 3.8 mA = -346);
#   - a velocity signal computed by the PLC (float32 m/s; optional: set `velocity: null` and
#     the backend estimates y_dot from position differences);
#   - a +-10 V analog output to the servo-valve amplifier (-27648..27648 counts = -10..+10 V)
#     and an amplifier enable word.
#
# Each field: SI = raw*scale + offset (reading); raw = round((SI - offset)/scale), clamped to
# [raw_min, raw_max] (writing). A reading outside [raw_min, raw_max] is invalid (NaN, reported).
# accuracy (optional, SI): the sensor's total error band +- (data sheet); the supervisor's
# pressure limits allow a reading this much (plus one count) beyond them before they count it.
# table: holding | input; type: int16 | uint16 | int32 | uint32 | float32;
# byte_order (bytes in a register) and word_order (registers of a 32-bit value): big | little.

connection:                 # defaults of the backend options (node parameters backend.<key> win)
  host: 127.0.0.1
  port: 5020                # 502 on a real bench (needs root for a server; the virtual bench uses 5020)
  device_id: 1              # Modbus unit id
  timeout_s: 0.05           # one request's reply time-out; a late reply drops the connection
  poll_rate_hz: 500         # device readings per second (the polling thread)
  stale_after_s: 0.02       # a reading older than this is served as NaN (sensors unknown)
  reconnect_min_s: 0.05     # reconnect back-off: first wait, doubled per failure ...
  reconnect_max_s: 2.0      # ... up to this
  connect_timeout_s: 1.0    # configure() fails (BackendError) if the bench does not answer in this time
  velocity_filter_s: 0.005  # time constant of the y_dot estimate when there is no velocity signal
  # Valve command and enable word on a second TCP connection of their own (a read never waits
  # behind a write), the default; "shared" for a device that takes a single client.
  # command_connection: own
  # Phase lock to the plant's ticks (real time, timing: thread): each read starts poll_lead_s
  # before a tick (default 3/4 of the period); sample() waits at most late_wait_s after its tick
  # for that reading (default a quarter period), else counts a late sample.
  # poll_lead_s: 0.0015
  # late_wait_s: 0.0005

defaults:
  byte_order: big           # Modbus standard: high byte first
  word_order: big           # high word first (ABCD); many PLCs use little (CDAB)

signals:
  position:                 # piston position y [m]; 0 m = mid-stroke
    table: input
    address: 0
    type: int32
    scale: 1.0e-6           # 1 um per count
    offset: -0.25           # the transducer's 0 is the retracted end stop (y = -0.25 m)
    raw_min: 0
    raw_max: 500000
    unit: m
  velocity:                 # piston velocity y_dot [m/s] (PLC-computed)
    table: input
    address: 2
    type: float32
    unit: m/s
  pressure_a:               # rodless chamber P1 [Pa]: 0..25 MPa over 4..20 mA = 0..27648 counts
    table: input
    address: 4
    type: int16
    scale: 904.2245370370371   # 25e6 Pa / 27648 counts
    offset: 0.0
    raw_min: -346           # 3.8 mA: below is a broken wire (NAMUR NE 43)
    raw_max: 28512          # 20.5 mA: above is a failed transducer
    unit: Pa
    accuracy: 1.25e5        # +-0.5 % of the 25 MPa span (a usual industrial transducer)
  pressure_b:               # rod chamber P2 [Pa], same transducer type
    table: input
    address: 5
    type: int16
    scale: 904.2245370370371
    offset: 0.0
    raw_min: -346
    raw_max: 28512
    unit: Pa
    accuracy: 1.25e5
  status:                   # bench status word (bits below)
    table: input
    address: 6
    type: uint16

status_bits:                # every bit of the status word: its number, and what it means to the stack
  # meaning: fault | estop (latch the plant neutral and disarmed; ~/reset once the bit has
  # cleared, then ~/arm) | not_ready (while armed: neutral, disarmed; ~/arm once ready again) |
  # ignore (read and reported only). when: set (default) | clear: which state of the bit is it.
  ready: {bit: 0, meaning: not_ready, when: clear}   # amplifier enabled and pump running: the valve follows
  fault: {bit: 1, meaning: fault}       # bench fault (pump tripped, amplifier fault): the valve is neutral
  watchdog: {bit: 2, meaning: not_ready}   # the bench's own command watchdog tripped (no write in time)
  estop: {bit: 3, meaning: estop}       # the bench's e-stop is pressed: the valve is neutral

commands:
  valve:                    # valve command u [V] as the model counts it (Table 1: +-100 V full scale)
    table: holding          # onto the amplifier's +-10 V input: 27648 counts = 10 V = u 100 V
    address: 0
    type: int16
    scale: 0.0036168981481481484   # 100 V / 27648 counts
    offset: 0.0
    raw_min: -27648
    raw_max: 27648
    unit: V
  enable:                   # amplifier enable word (written on activate / deactivate)
    table: holding
    address: 1
    type: uint16

enable_values:              # what the enable word holds
  enabled: 1
  disabled: 0

plausibility:               # sensor checks (ehs_ros/backends/plausibility.py); 0 = off. A spike or jump
                            # must exceed spike_threshold + max_rate*period: max_rate is the physical bound
  position: {frozen_after_s: 0.0, spike_threshold: 0.002, max_rate: 3.0}     # s; m; m/s
  velocity: {frozen_after_s: 0.0, spike_threshold: 0.0, max_rate: 0.0}       # off
  pressure_a: {frozen_after_s: 0.25, spike_threshold: 1.0e6, max_rate: 6.0e9}  # s; Pa; Pa/s
  pressure_b: {frozen_after_s: 0.25, spike_threshold: 1.0e6, max_rate: 6.0e9}

virtual_bench:              # the simulated bench (ehs-ros virtual-bench) only
  plant_file: plant_table1.yaml   # the cylinder behind the registers (ehs_ros/model.py)
  max_substep_s: 1.0e-5     # RK4 substep of the wall-clock integration
  tick_hz: 1000             # integration ticks when no request comes
  watchdog_s: 0.1           # valve neutral (status bit watchdog) when no valve write for this long
  control_port: 0           # JSON-lines fault-injection port (0: port + 1)
  sensor_noise_counts: 1.0  # ADC noise of the integer signals, standard deviation [counts]
