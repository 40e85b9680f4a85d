# Topic names, message types and QoS of the ehs_ros loop, with the reason for each choice.
# The nodes read this file (ehs_ros/topics.py); change a name here and every node follows.
# Names are relative (resolved under the node's namespace: with `-r __ns:=/rig1`,
# `plant/joint_state` is /rig1/plant/joint_state), so each namespace holds one complete loop;
# only /clock is absolute (the ROS sim-time convention; see docs/ros_loop.md "Namespaces").
# Units are SI throughout.
qos_profiles:
  control:
    # The closed loop. Lockstep needs every sample delivered (a lost command would stall the
    # plant), so reliable; keep_last with a deep queue so a slow subscriber (the recorder)
    # never loses a sample during a burst; volatile because a late joiner must not act on
    # stale measurements or commands.
    reliability: reliable
    durability: volatile
    history: keep_last
    depth: 1000
  latched:
    # Run settings (law, gains, plant file): published once and on change; transient_local
    # so a recorder or a tool that joins later still receives the current settings.
    reliability: reliable
    durability: transient_local
    history: keep_last
    depth: 1
  events:
    # Safety events: each one matters and must reach the bag; reliable and deep, volatile.
    reliability: reliable
    durability: volatile
    history: keep_last
    depth: 1000
  clock:
    # /clock in lockstep: every tick is meaningful to a sim-time subscriber.
    reliability: reliable
    durability: volatile
    history: keep_last
    depth: 100
topics:
  joint_state:
    name: plant/joint_state
    type: sensor_msgs/msg/JointState
    qos: control
    doc: >-
      Piston position y [m] (position[0]), velocity y_dot [m/s] (velocity[0]) and net force on
      the moving mass m*y_ddot [N] (effort[0]), joint name "cylinder". header.stamp is the
      sample time; the controller answers each stamp once.
  chamber_pressure_a:
    name: plant/chamber_pressure_a
    type: sensor_msgs/msg/FluidPressure
    qos: control
    doc: Rodless-chamber pressure P1 [Pa], same stamp as the joint state of its sample.
  chamber_pressure_b:
    name: plant/chamber_pressure_b
    type: sensor_msgs/msg/FluidPressure
    qos: control
    doc: Rod-chamber pressure P2 [Pa], same stamp as the joint state of its sample.
  valve_voltage:
    name: controller/valve_voltage
    type: sensor_msgs/msg/JointState
    qos: control
    doc: >-
      Servo-valve command voltage u [V] in effort[0], joint name "servo_valve"; effort[1],
      name "pairing_token", the pairing token the plant granted this controller (plant/pair,
      std_srvs/srv/Trigger; a random integer in [1, 2**53), exact as a float64; NaN before a
      pairing: the plant refuses a command without its token). header.stamp is the stamp of
      the measurement this command answers; header.frame_id is empty (it carries no identity).
      JointState because the common interfaces have no stamped scalar (ros2_control's
      forward_command_controller takes an unstamped std_msgs/Float64MultiArray on
      ~/commands instead); a reader that takes effort[0] reads u.
  diagnostics:
    name: controller/diagnostics
    type: diagnostic_msgs/msg/DiagnosticArray
    qos: control
    doc: >-
      One message per control step, header.stamp = the sample it answers; status[0] (name
      "step") holds one KeyValue per field, the value a float's shortest round-trip string:
      t_s, e_m, e_dot_m_per_s, e_ddot_m_per_s2, u_V, y_d_m, compute_s, period_s, latency_s.
      A standard type that PlotJuggler (<topic>/step/e_m) and Foxglove
      (status[0].values[:]{key=="e_m"}.value) both plot by name (ehs_ros/loop/step_diagnostics.py).
      Bags before issue 9 hold a std_msgs/msg/Float64MultiArray here (labels comma-joined in
      layout.dim[0].label); the readers take both.
  controller_settings:
    name: controller/settings
    type: std_msgs/msg/String
    qos: latched
    doc: JSON of the active law, its gains, period tau_s, derivative source, reference.
  plant_settings:
    name: plant/settings
    type: std_msgs/msg/String
    qos: latched
    doc: JSON of the plant backend, mode, parameters file and parameters.
  clock:
    name: /clock
    type: rosgraph_msgs/msg/Clock
    qos: clock
    doc: Simulated time, published by the plant in lockstep mode only.
  recorder_progress:
    name: recorder/progress
    type: std_msgs/msg/String
    qos: latched
    doc: >-
      JSON of the recorder's readiness and watermark (ready, missing, through_ns, written);
      the lockstep plant paces on it (docs/loop_protocol.md).
  plant_status:
    name: plant/status
    type: std_msgs/msg/String
    qos: latched
    doc: JSON counters of the plant (published per topic, refused commands, supervisor state), ~1 Hz and at stop.
  controller_status:
    name: controller/status
    type: std_msgs/msg/String
    qos: latched
    doc: JSON counters of the controller (published per topic, steps, repeated stamps), ~1 Hz and at stop.
  safety_events:
    name: plant/safety_events
    type: std_msgs/msg/String
    qos: events
    doc: One JSON object per safety event of the plant's supervisor (what, when, the value, the action taken).
  ros_diagnostics:
    name: /diagnostics
    type: diagnostic_msgs/msg/DiagnosticArray
    qos: events
    doc: >-
      ROS diagnostics of the plant and the controller (~1 Hz; levels and keys:
      ehs_ros/loop/diagnostics.py), absolute like every robot's /diagnostics.
