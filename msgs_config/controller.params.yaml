# ROS 2 parameters of the controller node (ehs_ros.nodes.controller), usable as
#   python -m ehs_ros.nodes.controller --ros-args --params-file msgs_config/controller.params.yaml
# Every value here is the node's default (gains: msgs_config/controllers.yaml, pid: the law's
# own). Gains are per law, "<law>.<gain>" (nested here), so switching law at run time
# (ros2 param set /controller law levant) uses that law's gains. SI units.
controller:
  ros__parameters:
    law: optimal_reaching               # levant | optimal_reaching | pid | quasi_continuous
    levant:
      alpha: 100.0                      # control magnitude [V]
      beta1: 3.0
      beta2: 20.0
      jerk_scale: 1.0                   # J [m/s^3] of the dimensionally consistent form
    quasi_continuous:
      alpha: 100.0
      beta1: 3.0
      beta2: 20.0
      jerk_scale: 1.0
    optimal_reaching:
      alpha: 100.0                      # [V]
      Km: 1000.0                        # lower bound of the input gain g [m/(s^3 V)]
      KM: 3000.0                        # upper bound of g [m/(s^3 V)]
      C: 30000.0                        # bound of the drift |h| [m/s^3]
    pid:
      alpha: 100.0                      # output clamp [V]
      kp: 1000.0                        # [V/m]
      ki: 0.0                           # [V/(m s)]
      kd: 0.0                           # [V s/m]
    reference:                          # y_d = amplitude sin(frequency t) + offset (scenario 1)
      amplitude_m: 0.05
      frequency_rad_per_s: 0.6283185307179586
      offset_m: 0.0
    activation_delay_s: 0.0             # u = 0 before this time [s] (scenario 2: 0.5)
    derivative_source: ideal            # ideal (F_net/m) | model (P1, P2, nominal model) | differentiator
    # u_max_V: 100.0                    # output clamp [V]; unset = the law's bound (alpha)
    differentiator_lipschitz_m_per_s3: 330000.0
    # Read-only:
    mode: lockstep                      # lockstep (a step per measurement) | realtime (a step per timer tick)
    rate_hz: 1000.0                     # control rate [Hz] (tau = 1/rate_hz); or tau_s; must match the plant's
    parameters_file: plant_table1.yaml  # nominal plant parameters (m, A1, A2, b, F_l)
    timing: thread                      # realtime clock: thread (phase-locked to the plant's samples) | ros_timer
    phase_fraction: 0.3                 # realtime thread: step this fraction of tau after each plant sample
    late_wait_fraction: 0.5             # realtime thread: wait up to this fraction of tau for a late sample
    compute_on_arrival: true            # realtime thread: step as soon as a fresh sample arrives; the tick guards
                                        #   the deadline (false: step on the tick only)
    executor: events                    # rclpy executor: events (EventsExecutor) | single_threaded
    realtime_priority: 50               # realtime mode: SCHED_FIFO priority 1..99 of the process; 0 = normal
