# ROS 2 parameters of the controller node (ehs_ros.nodes.controller), usable (after bash scripts/setup) as
#   .venv/bin/ehs-controller --ros-args --params-file msgs_config/controller.params.yaml
# GENERATED from ehs_ros/nodes/parameters.py (.venv/bin/python -m ehs_ros.nodes.parameters --write); do not edit.
# Every value is the node's default. "settable": may be changed while the node runs (ros2 param
# set); every other parameter is read-only. SI units; each comment says what is allowed.
controller:
  ros__parameters:
    law: optimal_reaching  # control law (the law registry, ehs_ros/laws/); one of levant, optimal_reaching, pid, quasi_continuous, settable
    levant:
      alpha: 100.0  # levant: control magnitude; a number > 0 [V], settable
      beta1: 3.0  # levant: inner gain (Levant's standard value 1); a number > 0 [1], settable
      beta2: 20.0  # levant: outer gain (Levant's standard value 2); a number > 0 [1], settable
      jerk_scale: 1.0  # levant: jerk scale J making the law dimensionally consistent; a number > 0 [m/s^3], settable
    optimal_reaching:
      alpha: 100.0  # optimal_reaching: control magnitude; a number > 0 [V], settable
      Km: 1000.0  # optimal_reaching: lower bound of the input gain g; a number > 0 [m/(s^3 V)], settable
      KM: 3000.0  # optimal_reaching: upper bound of the input gain g; a number > 0 [m/(s^3 V)], settable
      C: 30000.0  # optimal_reaching: bound of the drift |h|; a number >= 0 [m/s^3], settable
    pid:
      alpha: 100.0  # pid: output clamp; a number > 0 [V], settable
      kp: 1000.0  # pid: proportional gain; a number >= 0 [V/m], settable
      ki: 0.0  # pid: integral gain; a number >= 0 [V/(m s)], settable
      kd: 0.0  # pid: derivative gain; a number >= 0 [V s/m], settable
    quasi_continuous:
      alpha: 100.0  # quasi_continuous: control magnitude; a number > 0 [V], settable
      beta1: 3.0  # quasi_continuous: gain on |e|^(2/3) (Levant's standard value 1); a number > 0 [1], settable
      beta2: 20.0  # quasi_continuous: gain on N1^(1/2) (Levant's standard value 2); a number > 0 [1], settable
      jerk_scale: 1.0  # quasi_continuous: jerk scale J making the law dimensionally consistent; a number > 0 [m/s^3], settable
    reference:
      amplitude_m: 0.05  # y_d = amplitude sin(frequency t) + offset: amplitude; a number [m], settable
      frequency_rad_per_s: 0.6283185307179586  # y_d: angular frequency; a number [rad/s], settable
      offset_m: 0.0  # y_d: offset; a number [m], settable
    activation_delay_s: 0.0  # u = 0 before this time; a number >= 0 [s], settable
    derivative_source: ideal  # source of e_dot, e_ddot: ideal (F_net/m), model (P1, P2, nominal model) or differentiator; one of ideal, model, differentiator, settable
    u_max_V: 100.0  # output clamp: |u| <= min(u_max_V, the law's own bound alpha) (default: the bound of the law at start); a number > 0 [V], settable
    differentiator_lipschitz_m_per_s3: 330000.0  # Lipschitz bound L of the robust exact differentiator; a number > 0 [m/s^3], settable
    mode: lockstep  # loop mode: lockstep (deterministic, a step per sample) or realtime; one of lockstep, realtime
    tau_s: 0.001  # control period tau (a whole number of ns); rate_hz is its alias; a number > 0 [s]; rate_hz*tau_s = 1
    rate_hz: 1000.0  # control rate 1/tau (alias of tau_s); a number > 0 [Hz]; rate_hz*tau_s = 1
    parameters_file: plant_table1.yaml  # plant parameter YAML (a path, or a file name in msgs_config/); a string
    timing: thread  # realtime clock: thread (absolute deadlines, CLOCK_MONOTONIC) or ros_timer; one of thread, ros_timer
    phase_fraction: 0.3  # realtime thread: step this fraction of tau after the plant's sample instant; a number in [0, 1); phase_fraction + late_wait_fraction < 1
    late_wait_fraction: 0.5  # realtime thread: wait up to this fraction of tau for a sample that is late; a number in [0, 1); phase_fraction + late_wait_fraction < 1
    compute_on_arrival: true  # realtime thread: step as soon as a fresh sample arrives (the tick guards the deadline); false: step on the tick only; true or false
    executor: events  # rclpy executor: events (EventsExecutor) or single_threaded; one of events, single_threaded
    autostart: true  # configure and activate at start; false: wait for the lifecycle services (<node>/change_state); true or false
    realtime_priority: 50  # realtime mode: SCHED_FIFO priority 1..99 of the process; 0 = normal scheduling; an integer in [0, 99]
    cpu_wakeup_latency_us: 0  # while active (both modes), hold a PM QoS request that idle CPUs wake within this (/dev/cpu_dma_latency, as cyclictest; 0 = shallowest idle state, the CPUs poll when idle); -1 = no request; an integer in [-1, 2000000000] [us]
