# ROS 2 parameters of the plant node (ehs_ros.nodes.plant), usable as
#   python -m ehs_ros.nodes.plant --ros-args --params-file msgs_config/plant.params.yaml
# Every value here is the node's default; all are read-only while the node runs. SI units.
plant:
  ros__parameters:
    backend: sim                        # plant backend (ehs_ros/backends/): sim | modbus (realtime only, no F_net:
                                        #   controller derivative_source model or differentiator) | a plugin
                                        #   installed under the entry-point group ehs_ros.backends
    backend_options_file: ""            # YAML of backend options (path or name in msgs_config/); "" = none
    # backend.<key>: one parameter per option of the chosen backend, over the file; modbus:
    # backend.map_file (bench_modbus.yaml), backend.host, backend.port, backend.device_id,
    # backend.timeout_s, backend.poll_rate_hz, backend.stale_after_s, backend.reconnect_min_s,
    # backend.reconnect_max_s, backend.connect_timeout_s, backend.velocity_filter_s (defaults: the
    # map's connection section)
    parameters_file: plant_table1.yaml  # plant parameters: a path, or a file name in msgs_config/
    mode: lockstep                      # lockstep (deterministic, one step per command) | realtime
    rate_hz: 1000.0                     # sample rate [Hz]; or tau_s [s] instead (both: must agree)
    max_substep_s: 1.0e-5               # largest RK4 substep [s]
    duration_s: 0.0                     # run length [s]; 0 = forever. Lockstep: samples k = 0..round(duration/tau)
    wait_for_subscribers: 1             # joint_state subscribers to wait for before sample 0 (controller, + recorder)
    exit_when_done: false               # exit with code 0 once duration_s is reached
    lockstep_resend_s: 0.5              # lockstep: publish the current sample again after this long unanswered
    controller_timeout_s: 10.0          # lockstep: no answer of the paired controller this long: valve neutral, exit 1
    recorder_window: 0                  # lockstep: samples the plant may run ahead of the recorder's watermark
                                        #   (recorder_progress); 0 = no recorder pacing (ehs-ros run sets it)
    recorder_timeout_s: 30.0            # lockstep, recorder_window > 0: the recorder held the loop this long without
                                        #   progress: valve neutral, exit 1
    # Safety supervisor (ehs_ros/loop/supervisor.py), active in both modes with every backend:
    # auto_arm: true                    # arm once at start; not set: true for the sim backend, false otherwise
    #                                   #   (then call the ~/arm service: ros2 service call /plant/arm std_srvs/srv/Trigger)
    controller: ""                      # the only controller node accepted ("/ns/name" or a bare name); "" = the
                                        #   first one heard once armed
    valve_limit_V: 100.0                # commands saturate to +-valve_limit_V [V] (counted)
    slew_rate_V_per_s: 0.0              # largest rate of change of the applied command [V/s]; 0 = no limit
    # stale_timeout_s: 0.003            # realtime: commands older than this are dropped, and no fresh command
    #                                   #   within it drives the valve neutral [s]; not set: 3 periods
    # soft_stroke_min_m: -0.225         # soft stroke limits [m] -> neutral and disarmed; not set: 5 % of the
    # soft_stroke_max_m: 0.225          #   stroke inside the plant file's stroke_min_m / stroke_max_m
    # pressure_min_Pa: 0.0              # chamber pressure limits [Pa] -> neutral and disarmed; not set: the
    # pressure_max_Pa: 14.0e6           #   plant file's Pr_Pa / Ps_Pa
    status_period_s: 1.0                # plant_status (JSON counters) period [s]; also published once at stop
    timing: thread                      # realtime clock: thread (absolute deadlines, CLOCK_MONOTONIC) | ros_timer
    executor: events                    # rclpy executor: events (EventsExecutor) | single_threaded
    realtime_priority: 50               # realtime mode: SCHED_FIFO priority 1..99 of the process; 0 = normal
    # Optional overrides of the plant file (unset = the file's value), e.g.:
    # y0_m: 0.0                         # initial position [m]
    # v0_m_per_s: 0.0                   # initial velocity [m/s]
    # P1_0_Pa: 4.7e6                    # initial chamber pressures [Pa] (both or neither)
    # P2_0_Pa: 9.3e6
    # load_force_N: 0.0                 # external load F_l [N]
    # d1_amplitude_m_per_s2: 31.25      # matched disturbance d1 = a sin(w t) [m/s^2]
    # d1_frequency_rad_per_s: 1.0
    # d2_amplitude_N_per_s: 0.0         # force-rate disturbance [N/s]
    # d2_frequency_rad_per_s: 0.0
