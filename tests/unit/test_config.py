"""Config loading: the shipped file is valid; every kind of user error names file, key, value, allowed."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import pytest

from iiwa_comanip import resources
from iiwa_comanip.errors import ConfigError, PathError
from iiwa_comanip.runtime import config as cfgmod
from iiwa_comanip.runtime.config import UI_TOKEN_ENV, load_config, load_tool_file, schema_markdown


@pytest.fixture
def cfgdir(tmp_path: Path) -> Path:
    """A copy of the shipped config directory to edit."""
    d = tmp_path / "config"
    shutil.copytree(resources.config_dir(), d, ignore=shutil.ignore_patterns("runs"))
    return d


def edit(d: Path, old: str, new: str, file: str = "robot.toml") -> Path:
    p = d / file
    text = p.read_text()
    assert old in text, old
    p.write_text(text.replace(old, new, 1))
    return d / "robot.toml"


def error_of(path: Path, **kw: object) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        load_config(path, env={}, **kw)
    return info.value


def test_shipped_config_is_valid() -> None:
    c = load_config(env={})
    assert c.loop.rate_hz == 200.0 and c.loop.realtime.priority == 80
    assert c.can.bitrate == 1_000_000 and c.can.node_ids == (1, 2, 3, 4) and c.can.channel == "can0"
    assert c.robot.arms["left"].joints[0] == "left_joint_a1" and c.robot.arms["right"].tcp_frame == "right_tcp"
    assert c.robot.urdf == resources.urdf_path()
    assert c.tools["left"].mass_kg == 1.2 and c.tools["right"].com_m == (0.0, 0.0, 0.05)
    assert c.leds.backend == "fake" and c.audio.backend == "fake"
    assert (c.ui.bind_host, c.ui.port) == ("127.0.0.1", 8080)
    assert c.default_profile.name == "transit"
    assert c.paths.directory == resources.config_dir() / "paths"
    assert c.file == resources.config_dir() / "robot.toml"


def test_relative_paths_resolve_against_the_config_file(cfgdir: Path) -> None:
    c = load_config(cfgdir / "robot.toml", env={})
    assert c.robot.arms["left"].tool == cfgdir / "tools" / "left_default.toml"
    assert c.profiles.file == cfgdir / "profiles.toml" and c.recorder.directory is None


def test_missing_key(cfgdir: Path) -> None:
    path = edit(cfgdir, "wheel_radius_m = 0.1 ", "# wheel_radius_m removed ")
    e = error_of(path)
    assert (e.file, e.key, e.value) == (str(path), "platform.wheel_radius_m", None)
    assert str(e) == f"{path}: platform.wheel_radius_m = None: missing (required): a number in (0, 1] [m]"


def test_missing_section_reports_its_first_required_key(cfgdir: Path) -> None:
    text = (cfgdir / "robot.toml").read_text()
    start, end = text.index("[platform]"), text.index("[safety]")
    (cfgdir / "robot.toml").write_text(text[:start] + text[end:])
    assert error_of(cfgdir / "robot.toml").key == "platform.wheel_radius_m"


@pytest.mark.parametrize(("old", "new", "key", "value", "allowed"), [
    ("rate_hz = 200.0", 'rate_hz = "fast"', "loop.rate_hz", "fast", "a number in [10, 2000] [Hz]"),
    ("rate_hz = 200.0", "rate_hz = true", "loop.rate_hz", True, "a number in [10, 2000] [Hz]"),
    ("port = 8080", "port = 80.5", "ui.port", 80.5, "an integer in [1, 65535]"),
    ("lock_memory = true", "lock_memory = 1", "loop.realtime.lock_memory", 1, "true or false"),
    ('channel = "can0"', "channel = 0", "can.channel", 0, "a non-empty string"),
    ("node_ids = [1, 2, 3, 4]", "node_ids = 1", "can.node_ids", 1,
     "a list of 4 integers, each in [1, 127], no duplicates"),
    ("node_ids = [1, 2, 3, 4]", 'node_ids = [1, 2, "3", 4]', "can.node_ids[2]", "3", "an integer in [1, 127]"),
    ('backend = "fake"                 # "gpiod"', "backend = 3 #", "leds.backend", 3, "one of 'fake', 'gpiod'"),
])
def test_wrong_type(cfgdir: Path, old: str, new: str, key: str, value: object, allowed: str) -> None:
    e = error_of(edit(cfgdir, old, new))
    assert (e.key, e.value, e.allowed) == (key, value, allowed)
    assert key in str(e) and repr(value) in str(e) and str(cfgdir / "robot.toml") in str(e)


@pytest.mark.parametrize(("old", "new", "key", "value", "allowed"), [
    ("rate_hz = 200.0", "rate_hz = 5000.0", "loop.rate_hz", 5000.0, "a number in [10, 2000] [Hz]"),
    ("wheel_radius_m = 0.1", "wheel_radius_m = 0.0", "platform.wheel_radius_m", 0.0, "a number in (0, 1] [m]"),
    ("wheel_radius_m = 0.1", "wheel_radius_m = nan", "platform.wheel_radius_m", None, "a number in (0, 1] [m]"),
    ("priority = 80", "priority = 100", "loop.realtime.priority", 100, "an integer in [1, 99]"),
    ("node_ids = [1, 2, 3, 4]", "node_ids = [1, 2, 3, 128]", "can.node_ids[3]", 128, "an integer in [1, 127]"),
    ("node_ids = [1, 2, 3, 4]", "node_ids = [1, 2, 3]", "can.node_ids", [1, 2, 3],
     "a list of 4 integers, each in [1, 127], no duplicates"),
    ("node_ids = [1, 2, 3, 4]", "node_ids = [1, 2, 2, 4]", "can.node_ids", [1, 2, 2, 4],
     "a list of 4 integers, each in [1, 127], no duplicates"),
    ("directions = [1, -1, -1, 1]", "directions = [1, 0, -1, 1]", "can.directions[1]", 0, "one of -1, 1"),
    ("bitrate = 1000000", "bitrate = 1000001", "can.bitrate", 1000001,
     "one of 10000, 20000, 50000, 125000, 250000, 500000, 800000, 1000000 [bit/s]"),
    ('lane_mode = "projection"', 'lane_mode = "wide"', "paths.lane_mode", "wide", "one of 'projection', 'paper'"),
    ("projector_rotation_deg = 0 ", "projector_rotation_deg = 45 ", "ui.projector_rotation_deg", 45,
     "one of 0, 90, 180, 270 [deg]"),
])
def test_out_of_range(cfgdir: Path, old: str, new: str, key: str, value: object, allowed: str) -> None:
    e = error_of(edit(cfgdir, old, new))
    assert (e.key, e.allowed) == (key, allowed)
    if value is not None:
        assert e.value == value
    assert str(e).startswith(f"{cfgdir / 'robot.toml'}: {key} = ")


@pytest.mark.parametrize(("old", "new", "key", "suggestion"), [
    ("rate_hz = 200.0", "rate_hx = 200.0", "loop.rate_hx", "rate_hz"),
    ("priority = 80", "priorty = 80", "loop.realtime.priorty", "priority"),
    ("[recorder]", "[recorder]\nrate = 15.0", "recorder.rate", "rate_hz"),
    ("[safety]", "[saftey]", "saftey", "safety"),
    ('tcp_frame = "left_tcp"', 'tcp_frame = "left_tcp"\ntcp = "x"', "robot.arms.left.tcp", "tcp_frame"),
])
def test_unknown_key_is_caught_with_a_suggestion(cfgdir: Path, old: str, new: str, key: str,
                                                 suggestion: str) -> None:
    e = error_of(edit(cfgdir, old, new))
    assert e.key == key
    assert e.allowed.startswith("unknown key; allowed: ")
    assert suggestion in e.allowed.split(": ", 1)[1].split(", ")
    assert f"did you mean {suggestion!r}?" in str(e)


def test_toml_syntax_error_names_the_file(cfgdir: Path) -> None:
    e = error_of(edit(cfgdir, "rate_hz = 200.0", "rate_hz = = 200"))
    assert e.key == "(syntax)" and e.allowed == "valid TOML" and "line" in e.detail


def test_missing_file(tmp_path: Path) -> None:
    e = error_of(tmp_path / "nope.toml")
    assert e.key == "(file)" and "file not found" in str(e)


def test_referenced_files_must_exist(cfgdir: Path) -> None:
    e = error_of(edit(cfgdir, 'tool = "tools/left_default.toml"', 'tool = "tools/lefty.toml"'))
    assert e.key == "robot.arms.left.tool" and e.value == "tools/lefty.toml" and e.allowed == "an existing file"
    edit(cfgdir, 'tool = "tools/lefty.toml"', 'tool = "tools/left_default.toml"')
    e = error_of(edit(cfgdir, 'directory = "paths"', 'directory = "no_paths"'))
    assert e.key == "paths.directory" and e.allowed == "an existing directory"


def test_tool_file_errors_name_the_tool_file(cfgdir: Path) -> None:
    edit(cfgdir, "mass_kg = 1.2", "mass_kg = -1.0", file="tools/left_default.toml")
    e = error_of(cfgdir / "robot.toml")
    assert e.file == str(cfgdir / "tools" / "left_default.toml") and e.key == "mass_kg"
    assert e.allowed == "a number in [0, 7] [kg]"


def test_tool_file_for_the_wrong_arm(cfgdir: Path) -> None:
    edit(cfgdir, 'arm = "left"', 'arm = "right"', file="tools/left_default.toml")
    e = error_of(cfgdir / "robot.toml")
    assert e.key == "arm" and e.value == "right" and "'left'" in e.allowed


def test_tool_file_loader() -> None:
    t = load_tool_file(resources.config_dir() / "tools" / "left_default.toml")
    assert (t.arm, t.mass_kg, t.com_m, t.date) == ("left", 1.2, (0.0, 0.0, 0.05), "2024-01-15")
    assert t.params().mass_kg == 1.2


def test_profile_errors_are_config_errors_naming_the_profiles_file(cfgdir: Path) -> None:
    edit(cfgdir, "max_speed_m_s = 1.0", "max_speed_m_s = -1.0", file="profiles.toml")
    e = error_of(cfgdir / "robot.toml")
    assert e.file == str(cfgdir / "profiles.toml") and e.key == "profile.transit.max_speed_m_s"
    assert e.value == -1.0


def test_profile_unknown_key(cfgdir: Path) -> None:
    edit(cfgdir, "max_speed_m_s = 1.0", "max_speed_m_s = 1.0\nmax_sped = 2.0", file="profiles.toml")
    e = error_of(cfgdir / "robot.toml")
    assert e.key == "profile.transit.max_sped" and "unknown key" in e.allowed


def test_default_profile_must_exist(cfgdir: Path) -> None:
    e = error_of(edit(cfgdir, 'default = "transit"', 'default = "turbo"'))
    assert e.key == "profiles.default" and e.value == "turbo" and "positioning, transit" in e.allowed


def test_path_file_errors_propagate_as_path_errors(cfgdir: Path) -> None:
    (cfgdir / "paths" / "broken.toml").write_text('name = "broken"\n[[pose]]\nx = 0.0\ny = 0.0\n')
    with pytest.raises(PathError) as info:
        load_config(cfgdir / "robot.toml", env={})
    assert "broken.toml" in str(info.value)
    assert load_config(cfgdir / "robot.toml", env={}, load_paths=False).paths.paths == {}


@pytest.mark.parametrize(("old", "new", "key"), [
    ("consumer_timeout_ms = 300", "consumer_timeout_ms = 100", "can.consumer_timeout_ms"),
    ("rpdo_timeout_ms = 50", "rpdo_timeout_ms = 8", "can.rpdo_timeout_ms"),
    ('"right_joint_a1", "right_joint_a2"', '"left_joint_a1", "right_joint_a2"', "robot.arms.right.joints"),
    ("busy_wait_us = 200.0", "busy_wait_us = 4000.0\n# rate", "loop.busy_wait_us"),
])
def test_cross_checks(cfgdir: Path, old: str, new: str, key: str) -> None:
    if key == "loop.busy_wait_us":
        edit(cfgdir, "rate_hz = 200.0", "rate_hz = 500.0")
        edit(cfgdir, "rpdo_timeout_ms = 50", "rpdo_timeout_ms = 50")
    assert error_of(edit(cfgdir, old, new)).key == key


def test_ui_token_rules_and_environment_override(cfgdir: Path) -> None:
    path = edit(cfgdir, 'bind_host = "127.0.0.1"          # "0.0.0.0"', 'bind_host = "0.0.0.0" #')
    e = error_of(path)
    assert e.key == "ui.token" and "not loopback" in e.allowed
    c = load_config(path, env={UI_TOKEN_ENV: "s3cret-token-from-env"})
    assert c.ui.token == "s3cret-token-from-env" and c.ui.token_from_env
    with pytest.raises(ConfigError) as info:
        load_config(path, env={UI_TOKEN_ENV: "short"})
    assert info.value.key == "ui.token" and "short" not in str(info.value)   # secrets are not echoed


def test_arm_names_are_checked(cfgdir: Path) -> None:
    e = error_of(edit(cfgdir, "[robot.arms.left]", '[robot.arms."Left Arm"]'))
    assert e.key == "robot.arms.Left Arm"


def test_configuration_doc_is_generated_from_the_schema() -> None:
    doc = (Path(__file__).resolve().parents[2] / "docs" / "configuration.md").read_text()
    m = re.search(r"<!-- BEGIN GENERATED[^>]*-->\n(.*)<!-- END GENERATED -->", doc, re.S)
    assert m, "docs/configuration.md lacks the generated block"
    assert m.group(1) == schema_markdown(), "regenerate with: python -m iiwa_comanip.runtime.config"


def test_every_schema_key_is_documented_and_in_the_shipped_file() -> None:
    doc = schema_markdown()
    shipped = (resources.config_dir() / "robot.toml").read_text()
    for name, cls in cfgmod.SECTIONS.items():
        for f in cfgmod._schema_fields(cls):
            if cfgmod._is_mapping(cfgmod._hints(cls)[f.name]):
                continue
            assert f"`{name}.{f.name}`" in doc
            assert re.search(rf"^#?\s*{f.name}\s*=", shipped, re.M), f"{name}.{f.name} not in robot.toml"


def test_sender_lists_and_key_files_are_checked(cfgdir: Path) -> None:
    import os

    e = error_of(edit(cfgdir, 'allowed_senders = ["127.0.0.1"]', 'allowed_senders = ["127.0.0.1", "arm-1.local"]'))
    assert e.key == "arm_link.allowed_senders[1]" and e.value == "arm-1.local"
    edit(cfgdir, 'allowed_senders = ["127.0.0.1", "arm-1.local"]', 'allowed_senders = ["10.0.0.0/24"]')
    e = error_of(edit(cfgdir, 'stream_allowed_senders = ["127.0.0.1"]', "stream_allowed_senders = []"))
    assert e.key == "pose.stream_allowed_senders"
    edit(cfgdir, "stream_allowed_senders = []", 'stream_allowed_senders = ["10.0.1.5"]')
    key = cfgdir / "arm.key"
    key.write_text("ab" * 32 + "\n")
    os.chmod(key, 0o644)
    path = edit(cfgdir, '# hmac_key_file = "/etc/iiwa-comanip/arm_link.key"', 'hmac_key_file = "arm.key"')
    e = error_of(path)
    assert e.key == "arm_link.hmac_key_file" and "chmod 600" in e.detail
    os.chmod(key, 0o600)
    c = load_config(path, env={})
    assert c.arm_link.hmac_key_file == key and c.arm_link.allowed_senders == ("10.0.0.0/24",)
    assert c.pose.stream_allowed_senders == ("10.0.1.5",) and c.pose.stream_hmac_key_file is None
# ------------------------------------------------------------------ [arm_link] protocol, [arm_link.fri]
def test_fri_section_defaults_and_shipped_values() -> None:
    c = load_config(env={})
    assert c.arm_link.protocol == "udp"
    f = c.arm_link.fri
    assert (f.left_port, f.right_port, f.torque, f.measured_torque_sign, f.sunrise_load) == (
        30200, 30201, "measured", -1, "none")
    assert (f.left_robot_host, f.right_robot_host) == ("127.0.0.1", "127.0.0.1")


def test_fri_protocol_and_keys_load(cfgdir: Path) -> None:
    edit(cfgdir, 'protocol = "udp"', 'protocol = "fri"')
    edit(cfgdir, 'left_robot_host = "127.0.0.1"', 'left_robot_host = "172.31.1.147"')
    edit(cfgdir, 'torque = "measured"', 'torque = "external"')
    path = edit(cfgdir, 'sunrise_load = "none"', 'sunrise_load = "tool"')
    c = load_config(path, env={})
    assert c.arm_link.protocol == "fri"
    assert (c.arm_link.fri.left_robot_host, c.arm_link.fri.torque, c.arm_link.fri.sunrise_load) == (
        "172.31.1.147", "external", "tool")


@pytest.mark.parametrize(("old", "new", "key", "value", "allowed"), [
    ('protocol = "udp"', 'protocol = "kuka"', "arm_link.protocol", "kuka", "one of 'udp', 'fri'"),
    ('torque = "measured"', 'torque = "raw"', "arm_link.fri.torque", "raw", "one of 'measured', 'external'"),
    ("measured_torque_sign = -1", "measured_torque_sign = 2", "arm_link.fri.measured_torque_sign", 2,
     "one of -1, 1"),
    ('sunrise_load = "none"', 'sunrise_load = "part"', "arm_link.fri.sunrise_load", "part", "one of 'none', 'tool'"),
    ("left_port = 30200", "left_port = 70000", "arm_link.fri.left_port", 70000, "an integer in [1, 65535]"),
    ('left_robot_host = "127.0.0.1"', 'left_robot_host = "kuka-left"', "arm_link.fri.left_robot_host",
     "kuka-left", "an IPv4 address (e.g. 172.31.1.147)"),
    ("right_port = 30201", "right_port = 30200", "arm_link.fri.right_port", 30200,
     "a port other than arm_link.fri.left_port = 30200, or two different robot hosts (one port serves both arms "
     "only when the sender's address tells them apart)"),
    ("malformed_streak = 3", "malformed_streak = 0", "arm_link.fri.malformed_streak", 0,
     "an integer in [1, 1000] [datagrams]"),
    ("malformed_streak = 3", "malformed_steak = 3", "arm_link.fri.malformed_steak", 3, None),
])
def test_fri_key_errors_name_key_value_and_what_is_allowed(cfgdir: Path, old, new, key, value, allowed) -> None:
    e = error_of(edit(cfgdir, old, new))
    assert (e.key, e.value) == (key, value)
    if allowed is not None:
        assert e.allowed == allowed
    else:
        assert "unknown key" in e.allowed and "malformed_streak" in str(e)


def test_one_fri_port_for_both_arms_with_two_robot_hosts(cfgdir: Path) -> None:
    edit(cfgdir, "right_port = 30201", "right_port = 30200")
    path = edit(cfgdir, 'right_robot_host = "127.0.0.1"', 'right_robot_host = "172.31.1.149"')
    f = load_config(path, env={}).arm_link.fri
    assert (f.left_port, f.right_port, f.right_robot_host) == (30200, 30200, "172.31.1.149")
