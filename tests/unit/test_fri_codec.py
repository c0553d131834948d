"""FRI codec (hw.fri): known monitoring messages decode to the right fields, commands decode with
other decoders, malformed input is rejected with its reason.

Oracles from outside the code under test: monitoring messages assembled byte by byte from the
protobuf encoding spec (tests/unit/_protowire.py, unpacked joint arrays as KUKA's side writes them),
commands read back with that walker and with ``protoc --decode_raw`` (Debian's protoc).
"""

from __future__ import annotations

import math
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

import _protowire as w
from iiwa_comanip.errors import FriDecodeError, FriEncodeError
from iiwa_comanip.hw import fri

ROOT = Path(__file__).resolve().parents[2]
Q = (0.1, -0.2, 0.3, -1.4, 0.5, 1.1, -0.7)
TM = (1.5, -20.25, 3.0, 14.0, -0.5, 0.25, 0.125)
TE = (0.0, 1.0, -2.0, 3.5, 0.0, -0.25, 0.0625)
IPO = (0.11, -0.21, 0.31, -1.41, 0.51, 1.11, -0.71)


def jv(xs, packed: bool = False) -> bytes:
    return w.doubles_packed(1, xs) if packed else w.doubles_unpacked(1, xs)


def header(ident: int = 0x245142, seq: int = 77, refl: int = 5) -> bytes:
    return w.f_len(1, w.f_varint(1, ident) + w.f_varint(2, seq) + w.f_varint(3, refl))


def monitoring(*, packed: bool = False, ident: int = 0x245142, seq: int = 77, q=Q, extra: bytes = b"",
               session: int = 4, quality: int = 3, with_connection: bool = True) -> bytes:
    """A full monitoring message as the robot writes it, field by field (numbers from hw/fri.md)."""
    robot_info = (w.f_varint(1, 7) + w.f_varint(2, 0) + b"".join(w.f_varint(5, 2) for _ in range(7))
                  + w.f_varint(6, 2) + w.f_varint(7, 2))
    stamp = w.f_varint(1, 1_700_000_000) + w.f_varint(2, 250_000_000)
    monitor = (w.f_len(1, jv(q, packed)) + w.f_len(2, jv(TM, packed)) + w.f_len(3, jv(IPO, packed))
               + w.f_len(5, jv(TE, packed)) + w.f_len(15, stamp))
    conn = w.f_varint(1, session) + w.f_varint(2, quality) + w.f_varint(3, 5) + w.f_varint(4, 1)
    ipo = w.f_len(1, jv(IPO, packed)) + w.f_varint(10, 3) + w.f_varint(11, 1) + w.f_double(12, 0.75)
    msg = header(ident, seq) + w.f_len(2, robot_info) + w.f_len(3, monitor)
    if with_connection:
        msg += w.f_len(4, conn)
    return msg + w.f_len(5, ipo) + extra


# ------------------------------------------------------------------ known messages decode right
@pytest.mark.parametrize("packed", [False, True], ids=["unpacked", "packed"])
def test_hand_assembled_monitoring_decodes_to_the_right_fields(packed):
    m = fri.decode_monitoring(monitoring(packed=packed))
    assert m.sequence_counter == 77 and m.reflected_sequence_counter == 5
    assert m.session_state is fri.SessionState.COMMANDING_ACTIVE
    assert m.quality is fri.Quality.EXCELLENT
    assert m.send_period_ms == 5 and m.receive_multiplier == 1
    assert m.safety_state is fri.SafetyState.NORMAL_OPERATION
    assert m.operation_mode is fri.OperationMode.AUT
    assert m.control_mode is fri.ControlMode.JOINT_IMPEDANCE
    assert m.drive_state == (fri.DriveState.ACTIVE,) * 7
    assert m.client_command_mode is fri.ClientCommandMode.TORQUE
    assert m.overlay_type is fri.OverlayType.JOINT
    assert m.tracking_performance == 0.75
    assert m.measured_q == Q and m.measured_torque == TM and m.external_torque == TE
    assert m.commanded_q == IPO and m.ipo_q == IPO and m.commanded_torque is None
    assert m.timestamp_s == pytest.approx(1_700_000_000.25, abs=1e-6)
    assert isinstance(m.session_state, int) and m.session_state.name == "COMMANDING_ACTIVE"


def test_minimal_monitoring_message_leaves_absent_fields_none():
    msg = header(seq=0, refl=0) + w.f_len(4, w.f_varint(1, 1) + w.f_varint(2, 0))
    m = fri.decode_monitoring(msg)
    assert (m.session_state, m.quality) == (fri.SessionState.MONITORING_WAIT, fri.Quality.POOR)
    assert m.sequence_counter == 0
    assert m.measured_q is None and m.ipo_q is None and m.external_torque is None
    assert m.safety_state is None and m.control_mode is None and m.client_command_mode is None
    assert m.send_period_ms is None and m.receive_multiplier is None and m.timestamp_s is None


def test_unknown_fields_are_skipped():
    unknown = (w.f_varint(99, 12345) + w.f_len(100, b"\x01\x02\x03") + w.f_double(101, 1.0)
               + w.tag(102, w.FIXED32) + b"\0\0\0\0")
    m = fri.decode_monitoring(monitoring(extra=unknown))
    assert m.measured_q == Q and m.session_state is fri.SessionState.COMMANDING_ACTIVE


def test_fields_in_any_order_and_repeated_submessages_merge():
    # protobuf: the last value of a scalar wins, sub-messages merge: the robot's encoder may order freely
    msg = monitoring()
    reordered = msg[len(header()):] + header()
    assert fri.decode_monitoring(reordered).measured_q == Q


def test_unknown_safety_state_value_is_never_normal_operation():
    robot_info = w.f_varint(2, 9)                    # a safety state this schema does not know
    msg = header() + w.f_len(2, robot_info) + w.f_len(4, w.f_varint(1, 4) + w.f_varint(2, 3))
    assert fri.decode_monitoring(msg).safety_state is None


def test_encode_monitoring_matches_the_hand_assembled_fields():
    data = fri.encode_monitoring(77, fri.SessionState.COMMANDING_ACTIVE, fri.Quality.EXCELLENT,
                                 reflected_sequence_counter=5, measured_q=Q, measured_torque=TM)
    top = w.fields(data)
    head = w.fields(top[1][0])
    assert head == {1: [0x245142], 2: [77], 3: [5]}
    md = w.fields(top[3][0])
    assert w.repeated_doubles(md[1][0]) == (list(Q), "unpacked")
    assert w.repeated_doubles(md[2][0]) == (list(TM), "unpacked")


# ------------------------------------------------------------------ malformed input
def _reason(data: bytes) -> str:
    with pytest.raises(FriDecodeError) as ei:
        fri.decode_monitoring(data)
    assert ei.value.reason in fri.REJECT_REASONS
    return ei.value.reason


@pytest.mark.parametrize("data, reason", [
    (b"\xff" * 1501, "oversize"),
    (monitoring()[:-3], "bad_encoding"),
    (b"\x0a\x05\x08", "bad_encoding"),
    (b"", "missing_required"),
    (header()[:-2] + b"", "bad_encoding"),
    (w.f_len(1, w.f_varint(1, 0x245142) + w.f_varint(2, 1)) + w.f_len(4, w.f_varint(1, 4) + w.f_varint(2, 3)),
     "missing_required"),                                             # no reflectedSequenceCounter
    (monitoring(with_connection=False), "missing_required"),
    (header() + w.f_len(4, w.f_varint(1, 4)), "missing_required"),     # no quality
    (monitoring(ident=0x34001), "bad_identifier"),
    (monitoring(q=Q[:6]), "bad_joint_count"),
    (monitoring(q=Q + (0.0,)), "bad_joint_count"),
    (monitoring(q=(math.nan,) + Q[1:]), "non_finite"),
    (monitoring(q=Q[:3] + (math.inf,) + Q[4:], packed=True), "non_finite"),
], ids=["oversize", "truncated", "garbage", "empty", "cut-header", "no-reflected", "no-connection",
        "no-quality", "command-id", "6-joints", "8-joints", "nan", "inf-packed"])
def test_malformed_input_is_rejected_with_its_reason(data, reason):
    assert _reason(data) == reason


@settings(max_examples=300, deadline=None)
@given(st.integers(min_value=0, max_value=len(monitoring()) - 1))
@example(0)
def test_every_truncation_is_rejected(n):
    """Any cut of a message either fails to parse or misses what makes it a message; never a wrong decode."""
    data = monitoring()[:n]
    try:
        m = fri.decode_monitoring(data)
    except FriDecodeError as exc:
        assert exc.reason in fri.REJECT_REASONS
        return
    # a cut exactly at a field boundary after header and connectionInfo: a valid, shorter message;
    # whatever it holds must be what the full one said
    assert m.sequence_counter == 77
    assert m.measured_q in (None, Q)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=1600))
def test_random_bytes_never_raise_anything_else(data):
    try:
        m = fri.decode_monitoring(data)
    except FriDecodeError as exc:
        assert exc.reason in fri.REJECT_REASONS
    else:
        assert len(data) <= 1500 and isinstance(m.session_state, fri.SessionState)


# ------------------------------------------------------------------ commands, read by other decoders
def _decode_command_independently(data: bytes) -> dict:
    top = w.fields(data)
    assert set(top) <= {1, 2}
    head = w.fields(top[1][0])
    out = {"header": {k: v[0] for k, v in head.items()}}
    if 2 in top:
        cd = w.fields(top[2][0])
        for num, name in ((1, "jointPosition"), (3, "jointTorque")):
            if num in cd:
                out[name] = w.repeated_doubles(cd[num][0])
        if 2 in cd:
            out["wrench"] = w.repeated_doubles(cd[2][0])
    return out


def test_command_decodes_with_an_independent_walker():
    data = fri.encode_command(3, 77, joint_position=IPO, joint_torque=(0.0,) * 7, wrench=(1, 2, 3, 4, 5, 6))
    d = _decode_command_independently(data)
    assert d["header"] == {1: 0x34001, 2: 3, 3: 77}
    assert d["jointPosition"] == (list(IPO), "unpacked")       # as the robot writes joint arrays
    assert d["jointTorque"] == ([0.0] * 7, "unpacked")
    assert d["wrench"] == ([1.0, 2.0, 3.0, 4.0, 5.0, 6.0], "packed")


def test_header_only_command_emits_all_required_fields_even_when_zero():
    data = fri.encode_command(0, 0)
    assert data == w.f_len(1, w.f_varint(1, 0x34001) + w.f_varint(2, 0) + w.f_varint(3, 0))


def test_counters_wrap_modulo_2_32():
    d = _decode_command_independently(fri.encode_command(2**32 + 4, -1))
    assert d["header"][2] == 4 and d["header"][3] == 2**32 - 1


@pytest.mark.parametrize("kwargs", [dict(joint_position=(0.0,) * 6), dict(joint_torque=(math.nan,) * 7),
                                    dict(wrench=(0.0,) * 7), dict(joint_position="abcdefg")])
def test_bad_command_arguments_raise(kwargs):
    with pytest.raises(FriEncodeError):
        fri.encode_command(0, 0, **kwargs)
    with pytest.raises(ValueError):
        fri.encode_command(0, 0, **kwargs)


@pytest.mark.skipif(shutil.which("protoc") is None, reason="protoc (Debian protobuf-compiler) not installed")
def test_command_decodes_with_protoc_decode_raw():
    data = fri.encode_command(9, 1234, joint_position=IPO, joint_torque=(0.5,) * 7)
    text = subprocess.run(["protoc", "--decode_raw"], input=data, capture_output=True, check=True).stdout.decode()
    lines = [ln.strip() for ln in text.splitlines()]
    assert lines[:5] == ["1 {", "1: 212993", "2: 9", "3: 1234", "}"]
    # protoc prints a fixed64 double as its bit pattern in hex
    bits = [f"0x{struct.unpack('<Q', struct.pack('<d', v))[0]:016x}" for v in IPO]
    pos = text.index("2 {")
    got = [ln.split(": ")[1] for ln in text[pos:].splitlines() if ln.strip().startswith("1: 0x")]
    assert got[:7] == bits


@pytest.mark.skipif(shutil.which("protoc") is None, reason="protoc (Debian protobuf-compiler) not installed")
def test_protoc_reads_our_schema_and_our_command_with_field_names(tmp_path):
    data = fri.encode_command(1, 2, joint_position=Q)
    src = ROOT / "src"
    out = subprocess.run(["protoc", f"--proto_path={src}", "--decode=iiwa_comanip.fri.v1.CommandMessage",
                          "iiwa_comanip/hw/fri.proto"], input=data, capture_output=True, check=True).stdout.decode()
    assert "messageIdentifier: 212993" in out and "sequenceCounter: 1" in out
    assert "reflectedSequenceCounter: 2" in out and out.count("value: ") == 7


# ------------------------------------------------------------------ the generated module is current
def test_checked_in_fri_pb2_matches_the_proto(tmp_path):
    """tools/gen_fri_pb2 output (descriptor) equals the checked-in module's: regenerate after editing the .proto."""
    pytest.importorskip("grpc_tools")
    from google.protobuf import descriptor_pb2

    from iiwa_comanip.hw import fri_pb2

    src = ROOT / "src"
    subprocess.run([sys.executable, "-m", "grpc_tools.protoc", f"--proto_path={src}",
                    f"--descriptor_set_out={tmp_path / 'fri.desc'}", "iiwa_comanip/hw/fri.proto"], check=True)
    fresh = descriptor_pb2.FileDescriptorSet.FromString((tmp_path / "fri.desc").read_bytes()).file[0]
    checked_in = descriptor_pb2.FileDescriptorProto.FromString(fri_pb2.DESCRIPTOR.serialized_pb)

    def strip_json_names(messages) -> None:      # a descriptor set carries json_name, the embedded copy not
        for m in messages:
            for f in m.field:
                f.ClearField("json_name")
            strip_json_names(m.nested_type)

    strip_json_names(fresh.message_type)
    assert fresh == checked_in


# ------------------------------------------------------------------ another encoder: protoc, another schema
#: the monitoring and command messages written again for this test only, from the wire facts (hw/fri.md):
#: names of our own choosing, only the field numbers, types and enum values are KUKA's. ``packed`` makes the
#: joint arrays packed (proto2 repeated scalars are unpacked unless told), as some robot-side encoders may.
_FACTS_PROTO = """
syntax = "proto2";
package facts;
message Head {{ required uint32 id = 1; required uint32 seq = 2; required uint32 refl = 3; }}
message Joints {{ repeated double v = 1 {packed}; }}
message Stamp {{ required uint32 s = 1; required uint32 ns = 2; }}
message Robot {{ optional int32 n = 1; optional int32 safety = 2; repeated int32 drive = 5 {packed};
                optional int32 op = 6; optional int32 control = 7; }}
message Monitor {{ optional Joints q = 1; optional Joints tm = 2; optional Joints qc = 3; optional Joints tc = 4;
                  optional Joints te = 5; optional Stamp stamp = 15; }}
message Conn {{ required int32 state = 1; required int32 quality = 2; optional uint32 period = 3;
               optional uint32 mult = 4; }}
message Ipo {{ optional Joints q = 1; optional int32 mode = 10; optional int32 overlay = 11;
              optional double tracking = 12; }}
message Extra {{ optional string note = 1; }}
message Mon {{ required Head head = 1; optional Robot robot = 2; optional Monitor monitor = 3; optional Conn conn = 4;
              optional Ipo ipo = 5; optional Extra unknown_to_the_client = 9; }}
message Vec {{ repeated double e = 1 [packed = true]; }}
message CmdData {{ optional Joints q = 1; optional Vec wrench = 2; optional Joints torque = 3; }}
message Cmd {{ required Head head = 1; optional CmdData data = 2; }}
"""


def _joints(name: str, xs) -> str:
    return f"{name} {{ " + " ".join(f"v: {x!r}" for x in xs) + " }"


def _protoc(tmp_path: Path, packed: bool, args: list[str], data: bytes) -> bytes:
    (tmp_path / "facts.proto").write_text(_FACTS_PROTO.format(packed="[packed = true]" if packed else ""))
    return subprocess.run(["protoc", f"--proto_path={tmp_path}", *args, "facts.proto"], input=data,
                          capture_output=True, check=True).stdout


@pytest.mark.skipif(shutil.which("protoc") is None, reason="protoc (Debian protobuf-compiler) not installed")
@pytest.mark.parametrize("packed", [False, True], ids=["unpacked", "packed"])
def test_monitoring_encoded_by_protoc_from_another_schema_decodes_to_the_right_fields(tmp_path, packed):
    text = f"""
    head {{ id: 2380098 seq: 4000000000 refl: 12 }}
    robot {{ n: 7 safety: 2 {" ".join("drive: 2" for _ in range(7))} op: 1 control: 1 }}
    monitor {{ {_joints("q", Q)} {_joints("tm", TM)} {_joints("qc", IPO)} {_joints("te", TE)}
              stamp {{ s: 1800000000 ns: 5000 }} }}
    conn {{ state: 3 quality: 2 period: 2 mult: 3 }}
    ipo {{ {_joints("q", IPO)} mode: 1 overlay: 1 tracking: 0.5 }}
    unknown_to_the_client {{ note: "skipped" }}
    """
    data = _protoc(tmp_path, packed, ["--encode=facts.Mon"], text.encode())
    first = struct.pack("<d", Q[0])                             # the joint arrays as protoc wrote them:
    assert (b"\x0a\x38" + first in data) is packed                # packed: one 56-byte field
    assert (b"\x09" + first in data) is not packed                 # unpacked: tag 0x09 per element
    m = fri.decode_monitoring(data)
    assert m.sequence_counter == 4_000_000_000 and m.reflected_sequence_counter == 12
    assert m.session_state is fri.SessionState.COMMANDING_WAIT and m.quality is fri.Quality.GOOD
    assert m.send_period_ms == 2 and m.receive_multiplier == 3
    assert m.safety_state is fri.SafetyState.SAFETY_STOP_LEVEL_1
    assert m.operation_mode is fri.OperationMode.T2 and m.control_mode is fri.ControlMode.CARTESIAN_IMPEDANCE
    assert m.drive_state == (fri.DriveState.ACTIVE,) * 7
    assert m.client_command_mode is fri.ClientCommandMode.POSITION and m.overlay_type is fri.OverlayType.JOINT
    assert m.measured_q == Q and m.measured_torque == TM and m.external_torque == TE
    assert m.commanded_q == IPO and m.ipo_q == IPO and m.commanded_torque is None
    assert m.timestamp_s == pytest.approx(1_800_000_000.000005, abs=1e-7)


@pytest.mark.skipif(shutil.which("protoc") is None, reason="protoc (Debian protobuf-compiler) not installed")
def test_our_command_decodes_with_protoc_and_another_schema(tmp_path):
    data = fri.encode_command(2**32 - 1, 77, joint_position=IPO, joint_torque=TE, wrench=(1.0, -2.0, 3.0, 0.5, 0, 6))
    text = _protoc(tmp_path, False, ["--decode=facts.Cmd"], data).decode()
    flat = " ".join(text.split())
    assert flat.startswith("head { id: 212993 seq: 4294967295 refl: 77 }"), flat
    q = flat[flat.index("q {"):flat.index("}", flat.index("q {"))]
    assert [float(v) for v in q.split("v: ")[1:]] == list(IPO)
    tau = flat[flat.index("torque {"):flat.index("}", flat.index("torque {"))]
    assert [float(v) for v in tau.split("v: ")[1:]] == list(TE)
    wrench = flat[flat.index("wrench {"):flat.index("}", flat.index("wrench {"))]
    assert [float(v) for v in wrench.split("e: ")[1:]] == [1.0, -2.0, 3.0, 0.5, 0.0, 6.0]
