"""Exceptions of the bag writer; every message names the bad value and what is allowed."""

from __future__ import annotations

from ..errors import ConfigError, EhsError, RunError


class BagError(EhsError):
    """Base class of every error raised by :mod:`ehs_ros.bag`."""


class BagConfigError(BagError, ConfigError):
    """An option or argument is out of range (the message says which values are allowed)."""


class BagStateError(BagError, RuntimeError):
    """An operation does not fit the writer's state (e.g. write after close)."""


class UnknownTopicError(BagError, KeyError):
    """A message was written for a topic that was never added to the bag."""

    def __str__(self) -> str:  # KeyError would repr() the message
        return str(self.args[0]) if self.args else ""


class MessageDefinitionNotFoundError(BagError, LookupError):
    """No .msg file for a message type in any share directory that was searched."""


class BagFormatError(BagError, ValueError):
    """metadata.yaml or an .mcap file does not have the rosbag2 layout expected (bad input: exit 2)."""

    exit_code = ConfigError.exit_code


class RepairError(BagError, RunError):
    """A repair could not be carried out (no space, I/O error); nothing of the original was changed."""
