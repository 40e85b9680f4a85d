# ROS 2 parameters of the replay node (ehs_ros.nodes.replay), usable (after bash scripts/setup) as
#   .venv/bin/ehs-replay --ros-args --params-file msgs_config/replay.params.yaml
# GENERATED from ehs_ros/nodes/parameters.py (.venv/bin/python -m ehs_ros.nodes.parameters --write); do not edit.
# Every value is the node's default. "settable": may be changed while the node runs (ros2 param
# set); every other parameter is read-only. SI units; each comment says what is allowed.
replay:
  ros__parameters:
    bag: ''  # bag directory or .mcap/.db3 file (required); a string
    rate: 1.0  # playback rate factor; 0 = as fast as possible (settable: set_rate); a number >= 0, settable
    loop: false  # play again at the end; true or false
    start_offset_s: 0.0  # bag seconds skipped from the first message; a number in [0, 1e+09] [s]
    duration_s: 0.0  # bag seconds played; 0 = to the end; a number in [0, 1e+09] [s]
    delay_s: 0.0  # wall seconds to wait before playing; a number in [0, 1e+09] [s]
    topics: []  # topics to play; [] = all; a list of strings
    topics_regex: ''  # also play topics matching this regex; '' = none; a string
    exclude_topics: []  # topics not to play; a list of strings
    exclude_regex: ''  # do not play topics matching this regex; '' = none; a string
    clock: 0.0  # publish /clock at this rate with the bag time; 0 = off; a number >= 0 [Hz]
    start_paused: false  # start paused; true or false
    qos_profile_overrides_path: ''  # rosbag2 QoS overrides YAML; '' = none; a string
    namespace: ''  # play only the ehs_ros loop of this namespace (e.g. /rig1); '' = every topic; a string
    best_effort: false  # play the readable part of a damaged bag; true or false
    strict: false  # any message not delivered (not played, not acknowledged, published with no subscriber matched) is an error: exit 1; true or false
    quiet: false  # no progress lines; true or false
    realtime_priority: 50  # SCHED_FIFO priority 1..99 of the player thread when rate > 0; 0 = normal scheduling; an integer in [0, 99]
    wait_for_all_acked_s: 5.0  # at the end, wait at most this long for every subscriber to acknowledge the reliable messages; 0 = no wait; a number >= 0 [s]
    seek_s: 0.0  # set to seek: seconds after the bag's first message (settable); a number in [0, 1e+09] [s], settable
