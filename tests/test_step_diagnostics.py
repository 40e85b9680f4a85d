"""The per-step diagnostics as a DiagnosticArray (issue 9, item 4): the controller's encoder
against rclpy's own (de)serializer, the fast decoder, and the readers of both the new type and
the former Float64MultiArray."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from ehs_ros import topics
from ehs_ros.loop.step_diagnostics import (DIAGNOSTIC_FIELDS, LEGACY_TYPE_NAME, STATUS_NAME, TYPE_NAME,
                                           StepDiagnosticsEncoder, decode, to_float)
from ehs_ros.runs import read_run
from ehs_ros.study.synthetic import write_series_bag

VALUES = (0.123, -1.2345678901234567e-05, 3.0, -4e300, 12.5, 5e-324, 3.1e-6, math.nan, -math.inf)


def test_the_topic_is_a_standard_diagnostic_array() -> None:
    assert topics.topic_type("diagnostics") == TYPE_NAME == "diagnostic_msgs/msg/DiagnosticArray"
    assert topics.topic_name("diagnostics", "/rig1") == "/rig1/controller/diagnostics"


@pytest.mark.parametrize("frame_id, status", [("", STATUS_NAME), ("ab", "x"), ("abc", "step_2"), ("abcd", "yz")])
def test_encoder_matches_what_rclpy_reads(frame_id: str, status: str) -> None:
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.serialization import deserialize_message

    stamp = 1_700_000_000_123_456_789
    data = StepDiagnosticsEncoder(DIAGNOSTIC_FIELDS, status, frame_id).encode(stamp, VALUES)
    msg = deserialize_message(data, DiagnosticArray)
    assert msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec == stamp
    assert msg.header.frame_id == frame_id
    (st,) = msg.status
    assert st.name == status and st.level == b"\x00" and st.message == "" and st.hardware_id == ""
    assert [kv.key for kv in st.values] == list(DIAGNOSTIC_FIELDS)
    got = [float(kv.value) for kv in st.values]
    assert got[:7] == list(VALUES[:7]) and math.isnan(got[7]) and got[8] == -math.inf   # lossless
    assert decode(data) == (stamp, {kv.key: kv.value for kv in st.values})


def test_decoder_reads_rclpy_serialized_messages_and_refuses_garbage() -> None:
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from rclpy.serialization import serialize_message

    msg = DiagnosticArray()
    msg.header.stamp.sec, msg.header.stamp.nanosec = 5, 7
    msg.status = [DiagnosticStatus(name="n", values=[KeyValue(key="e_m", value="1e-3"),
                                                     KeyValue(key="u_V", value="-2.5")])]
    data = serialize_message(msg)
    assert decode(data) == (5_000_000_007, {"e_m": "1e-3", "u_V": "-2.5"})
    assert decode(data[:-3]) is None                   # truncated
    assert decode(b"\x00\x00" + data[2:]) is None       # big-endian: left to the full deserializer
    assert decode(b"") is None
    assert to_float("x") != to_float("x") and to_float("2.5") == 2.5


def test_numpy_floats_are_written_as_plain_numbers() -> None:
    data = StepDiagnosticsEncoder(("a", "b")).encode(0, (np.float64(1.5), np.float32(0.25)))
    assert decode(data)[1] == {"a": "1.5", "b": "0.25"}


def _series(n: int = 300) -> dict[str, np.ndarray]:
    t = np.arange(n) * 1e-3
    return {"t": t, "e": 1e-3 * np.exp(-3 * t), "u": np.sin(7 * t), "y": 0.01 * t, "e_dot": np.cos(t),
            "e_ddot": -np.sin(t) / 3, "y_d": 0.05 * np.sin(t)}


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_new_and_former_diagnostics_read_the_same(tmp_path: Path, storage: str) -> None:
    series = _series()
    settings = {"law": "levant", "tau_s": 1e-3}
    new = read_run(write_series_bag(tmp_path / "new", series, settings, storage=storage))
    old = read_run(write_series_bag(tmp_path / "old", series, settings, storage=storage, legacy_diagnostics=True))
    assert new.topics["/controller/diagnostics"] == TYPE_NAME
    assert old.topics["/controller/diagnostics"] == LEGACY_TYPE_NAME
    assert list(new.diagnostics) == list(old.diagnostics) == list(DIAGNOSTIC_FIELDS)
    for name in DIAGNOSTIC_FIELDS:
        np.testing.assert_array_equal(new.diagnostics[name], old.diagnostics[name], err_msg=name)
    np.testing.assert_array_equal(new.diagnostics["e_m"], series["e"])       # exact, through the strings
    assert new.metrics()["mean_abs_error_m"] == old.metrics()["mean_abs_error_m"]


def test_the_controller_writes_the_fields_in_their_order() -> None:
    from ehs_ros.nodes.controller import WRITTEN_FIELDS

    assert WRITTEN_FIELDS == DIAGNOSTIC_FIELDS


@pytest.mark.parametrize("t_ns", [0, 1, 2345, 999_999_999, 1_000_000_000, 3_600_123_456_789, -2345, -1_000_000_001])
def test_seconds_text_is_the_exact_decimal_of_whole_nanoseconds(t_ns: int) -> None:
    from decimal import Decimal

    from ehs_ros.loop.step_diagnostics import seconds_text

    text = seconds_text(t_ns)
    assert Decimal(text) == Decimal(t_ns) / Decimal(10**9)          # exact
    assert float(text) == float(f"{t_ns}e-9")                        # read back: the nearest double


def test_encode_texts_is_encode_of_the_values_written_as_text() -> None:
    encoder = StepDiagnosticsEncoder(DIAGNOSTIC_FIELDS)
    assert encoder.encode_texts(12345, [repr(v) for v in VALUES]) == encoder.encode(12345, VALUES)
    data = encoder.encode_texts(7, ["0.5"] * 6 + ["0.000002345", "nan", "nan"])
    assert decode(data)[1]["compute_s"] == "0.000002345" and to_float("0.000002345") == 2.345e-06
    with pytest.raises(ValueError, match="3 values for 9 fields"):
        encoder.encode_texts(0, ["1", "2", "3"])
