"""ROS-free loop logic: the plant's and the controller's protocols (lockstep, realtime), the
safety supervisor and the recorder's completeness accounting.

Everything here is plain Python, unit-tested without DDS; the nodes in :mod:`ehs_ros.nodes`
are adapters that wire topics, parameters and services to these objects. The contract between
the nodes is docs/loop_protocol.md.
"""
