# ROS 2 parameters of the plant node (ehs_ros.nodes.plant), usable (after bash scripts/setup) as
#   .venv/bin/ehs-plant --ros-args --params-file msgs_config/plant.params.yaml
# GENERATED from ehs_ros/nodes/parameters.py (.venv/bin/python -m ehs_ros.nodes.parameters --write); do not edit.
# Every value is the node's default. "settable": may be changed while the node runs (ros2 param
# set); every other parameter is read-only. SI units; each comment says what is allowed.
plant:
  ros__parameters:
    backend: sim  # plant backend (ehs_ros/backends/, or a plugin of the entry-point group ehs_ros.backends); one of modbus, sim
    backend_options_file: ''  # YAML of backend options (a path or a name in msgs_config/); '' = none; the backend.<key> parameters win over it; a string
    parameters_file: plant_table1.yaml  # plant parameter YAML (a path, or a file name in msgs_config/); a string
    mode: lockstep  # loop mode: lockstep (deterministic, a step per sample) or realtime; one of lockstep, realtime
    tau_s: 0.001  # sample/control period tau (a whole number of ns); rate_hz is its alias; a number > 0 [s]; rate_hz*tau_s = 1
    rate_hz: 1000.0  # sample/control rate 1/tau (alias of tau_s); a number > 0 [Hz]; rate_hz*tau_s = 1
    max_substep_s: 1.0e-05  # largest RK4 substep; a number > 0 [s]
    duration_s: 0.0  # run length; 0 = forever (lockstep: samples k = 0..round(duration/tau)); bounded (11.6 days): sample times stay exact in float64 ns; a number in [0, 1e+06] [s]
    y0_m: 0.0  # initial position (default: the plant file's y0_m); a number [m]
    v0_m_per_s: 0.0  # initial velocity (default: the plant file's v0_m_per_s); a number [m/s]
    P1_0_Pa: 4728476.821192053  # initial pressure of chamber A (both or neither) (default: the plant file's P1_0_Pa, else its x3(0) = 0 choice with P1 + P2 = Ps + Pr); a number [Pa]
    P2_0_Pa: 9271523.178807946  # initial pressure of chamber B (both or neither) (default: the plant file's P2_0_Pa, else its x3(0) = 0 choice with P1 + P2 = Ps + Pr); a number [Pa]
    load_force_N: 0.0  # external load F_l (default: the plant file's load_force_N); a number [N]
    d1_amplitude_m_per_s2: 31.25  # matched disturbance d1 = a sin(w t): amplitude (default: the plant file's d1_amplitude_m_per_s2); a number [m/s^2]
    d1_frequency_rad_per_s: 1.0  # matched disturbance d1: angular frequency (default: the plant file's d1_frequency_rad_per_s); a number [rad/s]
    d2_amplitude_N_per_s: 0.0  # force-rate disturbance d2: amplitude (default: the plant file's d2_amplitude_N_per_s); a number [N/s]
    d2_frequency_rad_per_s: 0.0  # force-rate disturbance d2: angular frequency (default: the plant file's d2_frequency_rad_per_s); a number [rad/s]
    wait_for_subscribers: 1  # joint_state subscribers to wait for before the first sample; an integer >= 0
    exit_when_done: false  # exit (code 0) once duration_s is reached; true or false
    lockstep_resend_s: 0.5  # lockstep: publish the current sample again after this long without its command; a number > 0 [s]
    controller_timeout_s: 10.0  # lockstep: give up (valve neutral, exit 1) after this long without an answer of the paired controller; a number > 0 [s]
    recorder_window: 0  # lockstep: samples the plant may run ahead of the recorder's watermark; 0 = no pacing; an integer >= 0; below the per-step topics' queue depth
    wait_for_recorder: false  # realtime: take no sample before the recorder is ready and matched by every per-step publisher (a realtime sample cannot be re-sent); give up after recorder_timeout_s; true or false
    recorder_timeout_s: 30.0  # lockstep with recorder_window > 0: give up after the recorder held the loop this long without progress; realtime with wait_for_recorder: after this long without the recorder at start; a number > 0 [s]
    auto_arm: true  # arm once at start (default: true for the sim backend, false otherwise); true or false
    controller: ''  # the only controller node that may pair (fully qualified, or a bare name); '' = the one publisher of the command topic when it asks (plant/pair); a string
    valve_limit_V: 100.0  # valve command saturation |u| <= this; at most the valve's full scale (Table 1); a number in (0, 100] [V]
    slew_rate_V_per_s: 0.0  # largest rate of change of the valve command; 0 = off; a number >= 0 [V/s]
    neutral_ramp_V_per_s: 736.1  # realtime: after every neutral phase (arm, re-arm, a fresh command after the stale-command neutral) the command ramps in from 0 V: |u| grows at most this fast; 0 = off; not used in lockstep (default: 100 V in 10 periods of the hydraulic natural frequency of the plant file, ehs_ros/loop/supervisor.py); a number >= 0 [V/s]
    stale_timeout_s: 0.02  # realtime: drop commands older than this; hold the last one this long after its sample, then ramp to neutral (default: 3 periods, at least 0.02 s); a number > 0 [s]
    valve_bandwidth_hz: 50.0  # realtime: after the stale timeout the valve ramps to neutral at valve_limit_V * this (full scale in one period of the valve's bandwidth; under slew_rate_V_per_s if set); 0 = a step; a number >= 0 [Hz]
    soft_stroke_min_m: -0.225  # soft stroke limit: neutral and disarmed below (default: 5 % of the stroke inside stroke_min_m); a number [m]
    soft_stroke_max_m: 0.225  # soft stroke limit: neutral and disarmed above (default: 5 % of the stroke inside stroke_max_m); a number [m]
    pressure_min_Pa: 0.0  # chamber pressure limit: neutral and disarmed below (default: the plant file's Pr_Pa); a number [Pa]
    pressure_max_Pa: 14000000.0  # chamber pressure limit: neutral and disarmed above (default: the plant file's Ps_Pa); a number [Pa]
    status_period_s: 1.0  # plant_status publication period; a number > 0 [s]
    machine_check: ''  # realtime: the machine check this run is made on (JSON of ehs-ros check-realtime; ehs-ros run sets it), kept in plant_settings and so in the bag; '' = none; a string
    timing: thread  # realtime clock: thread (absolute deadlines, CLOCK_MONOTONIC) or ros_timer; one of thread, ros_timer
    executor: events  # rclpy executor: events (EventsExecutor) or single_threaded; one of events, single_threaded
    autostart: true  # configure and activate at start; false: wait for the lifecycle services (<node>/change_state); true or false
    realtime_priority: 50  # realtime mode: SCHED_FIFO priority 1..99 of the process; 0 = normal scheduling; an integer in [0, 99]
    cpu_wakeup_latency_us: 0  # while active (both modes), hold a PM QoS request that idle CPUs wake within this (/dev/cpu_dma_latency, as cyclictest; 0 = shallowest idle state, the CPUs poll when idle); -1 = no request; an integer in [-1, 2000000000] [us]
