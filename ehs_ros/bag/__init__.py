"""rosbag2-compatible bag writing (storage ``mcap``) in pure Python, plus repair of killed bags.

Public API (see README.md beside this file)::

    from ehs_ros.bag import BagWriter, BagWriterOptions, SplitPolicy, TopicMetadata
    with BagWriter("bags/run1", BagWriterOptions(split=SplitPolicy(max_bytes=64 << 20))) as bag:
        handle = bag.add_topic(TopicMetadata("/plant/joint_state", "sensor_msgs/msg/JointState"))
        bag.write(handle, cdr_bytes, log_time_ns=time.time_ns())

    from ehs_ros.bag import repair_bag, verify_bag
    verify_bag("bags/run1").intact  # every chunk CRC-checked; .describe() says what is damaged
    repair_bag("bags/killed_run")   # salvage every readable chunk, report the loss, rebuild metadata.yaml

    from ehs_ros.bag import open_bag          # any rosbag2 bag (rosbags): mcap/sqlite3, v4-v9
    with open_bag("bags/run1") as bag:        # BagReadError names the file and what is wrong
        for msg in bag.messages(topics=[...], start_ns=..., end_ns=...):
            msg.topic, msg.data, msg.log_time_ns, msg.publish_time_ns

Nothing here imports rclpy.
"""

from .cdr import header_stamp_ns
from .errors import (
    BagConfigError,
    BagError,
    BagFormatError,
    BagStateError,
    MessageDefinitionNotFoundError,
    RepairError,
    UnknownTopicError,
)
from .metadata import (
    BagMetadata,
    FileInformation,
    TopicInformation,
    TopicMetadata,
    dump_metadata,
    parse_metadata,
    read_metadata,
    write_metadata,
)
from .msgdef import MessageDefinition, load_message_definition, starts_with_header, type_description_hash
from .reader import BagReadError, BagReader, RawMessage, TopicInfo, open_bag
from .qos import INFINITE, UNSPECIFIED, QosDuration, QosProfileRecord, parse_qos_profiles, serialize_qos_profiles
from .repair import FileReport, RepairReport, reindex_bag, repair_bag
from .verify import BagHealth, Damage, FileHealth, verify_bag
from .writer import BagWriter, BagWriterOptions, FlushPolicy, SplitPolicy, TopicHandle

__all__ = [
    "BagConfigError", "BagError", "BagFormatError", "BagHealth", "BagMetadata", "BagReadError",
    "BagReader", "BagStateError", "BagWriter", "Damage", "FileHealth", "RawMessage", "RepairError",
    "TopicInfo", "open_bag", "verify_bag",
    "BagWriterOptions", "FileInformation", "FileReport", "FlushPolicy", "INFINITE",
    "MessageDefinition", "MessageDefinitionNotFoundError", "QosDuration", "QosProfileRecord",
    "RepairReport", "SplitPolicy", "TopicHandle", "TopicInformation", "TopicMetadata",
    "UNSPECIFIED", "UnknownTopicError", "dump_metadata", "header_stamp_ns",
    "load_message_definition", "parse_metadata", "parse_qos_profiles", "read_metadata",
    "reindex_bag", "repair_bag", "serialize_qos_profiles", "starts_with_header",
    "type_description_hash", "write_metadata",
]
