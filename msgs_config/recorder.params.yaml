# ROS 2 parameters of the recorder node (ehs_ros.nodes.recorder), usable (after bash scripts/setup) as
#   .venv/bin/ehs-recorder --ros-args --params-file msgs_config/recorder.params.yaml
# GENERATED from ehs_ros/nodes/parameters.py (.venv/bin/python -m ehs_ros.nodes.parameters --write); do not edit.
# Every value is the node's default. "settable": may be changed while the node runs (ros2 param
# set); every other parameter is read-only. SI units; each comment says what is allowed.
recorder:
  ros__parameters:
    # output_dir: (not written: bags/<start time>) # bag directory to create (default: bags/<YYYY_MM_DD-HH_MM_SS> at start; in a namespace bags/<namespace>_<YYYY_MM_DD-HH_MM_SS>, e.g. bags/rig1_..., so rigs side by side differ); a string
    # topics: (not written: every topic of topics.yaml) # topics to record (default: every topic of topics.yaml but the recorder's own progress topic); a list of strings
    max_bag_size_bytes: 0  # split the bag at this size; 0 = no split by size; an integer >= 0 [B]
    max_bag_duration_s: 0.0  # split the bag after this long; 0 = no split by time; a number >= 0 [s]
    discovery_period_s: 0.5  # look for the publishers of topics not yet seen this often; a number > 0 [s]
    executor: events  # rclpy executor: events (EventsExecutor) or single_threaded; one of events, single_threaded
    queue_depth: 0  # subscription queue depth; 0 = the depth of topics.yaml (may only deepen it); an integer >= 0
    drain_timeout_s: 5.0  # at stop: wait this long for the messages still in flight; a number >= 0 [s]
    realtime_priority: 0  # SCHED_FIFO priority 1..99 of the recorder; 0 = normal scheduling; an integer in [0, 99]
