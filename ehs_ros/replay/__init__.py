"""Replaying bags: the ROS-free player core (:mod:`.player`) and the QoS choices for replay
(:mod:`.qos`). The ``replay`` node (``ehs_ros.nodes.replay``) wires them to rclpy."""

from .player import MonotonicClock, Player, PlayOptions, PlayStatus, select_topics

__all__ = ["MonotonicClock", "Player", "PlayOptions", "PlayStatus", "select_topics"]
