"""The experiment's process graph (no rclpy): commands, parameter file, environment, stopping."""

import sys
import textwrap
from xml.etree import ElementTree

import pytest
import yaml

from stiffness_node import graph
from stiffness_node.graph import NodeSpec, ProcessGraph


def test_node_command_prefers_the_console_script_beside_the_interpreter():
    for executable in graph.NODE_ENTRY_POINTS:
        command = graph.node_command(executable)
        assert command[0].endswith("/" + executable) or command[:2] == [sys.executable, "-c"]
    with pytest.raises(ValueError, match="unknown node 'talker'"):
        graph.node_command("talker")


def test_argv_names_the_node_the_parameter_file_and_remappings(tmp_path):
    spec = NodeSpec("iiwa_ik", "ik_left", {"method": "nr"}, {"/teleop/ee_target": "/left/target"})
    argv = spec.argv(tmp_path / "p.yaml")
    assert argv[argv.index("--ros-args") :] == [
        "--ros-args",
        "-r",
        "__node:=ik_left",
        "--params-file",
        str(tmp_path / "p.yaml"),
        "-r",
        "/teleop/ee_target:=/left/target",
    ]


def test_parameter_file_is_ros2_yaml(tmp_path):
    specs = [
        NodeSpec("iiwa_ik", "iiwa_ik", {"method": "lm", "command_period_s": 0.002}),
        NodeSpec("sim_bridge", "sim_bridge", {"period_s": 0.002, "initial_positions": [0.0] * 7}),
    ]
    g = ProcessGraph(specs, tmp_path)
    document = yaml.safe_load(g.parameter_file.read_text())
    assert document == {
        "iiwa_ik": {"ros__parameters": {"method": "lm", "command_period_s": 0.002}},
        "sim_bridge": {"ros__parameters": {"period_s": 0.002, "initial_positions": [0.0] * 7}},
    }
    with pytest.raises(ValueError, match="unique"):
        ProcessGraph(specs + specs[:1], tmp_path)


def test_environment_keeps_discovery_on_this_machine():
    env = graph.graph_environment({"PATH": "/bin"}, domain_id=42)
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST" and env["ROS_DOMAIN_ID"] == "42"
    assert (
        graph.graph_environment({"ROS_AUTOMATIC_DISCOVERY_RANGE": "OFF"})[
            "ROS_AUTOMATIC_DISCOVERY_RANGE"
        ]
        == "OFF"
    )
    with pytest.raises(ValueError, match="domain_id"):
        graph.graph_environment({}, domain_id=300)


def test_environment_gives_the_graph_fastdds_profile_unless_the_caller_has_one():
    profile = graph.graph_environment({})["FASTRTPS_DEFAULT_PROFILES_FILE"]
    assert profile == str(graph.fastdds_profile_path())
    own = {"FASTRTPS_DEFAULT_PROFILES_FILE": "/etc/mine.xml"}
    assert graph.graph_environment(own)["FASTRTPS_DEFAULT_PROFILES_FILE"] == "/etc/mine.xml"


def test_the_recorder_gets_its_own_profile_where_the_graph_has_the_graphs():
    env = graph.graph_environment({})
    recorder = graph.node_environment("recorder", env)["FASTRTPS_DEFAULT_PROFILES_FILE"]
    assert recorder == str(graph.fastdds_profile_path("fastdds_recorder.xml"))
    assert graph.node_environment("iiwa_ik", env) == env
    own = graph.graph_environment({"FASTRTPS_DEFAULT_PROFILES_FILE": "/etc/mine.xml"})
    assert graph.node_environment("recorder", own) == own


@pytest.mark.parametrize("profile", ["fastdds_graph.xml", "fastdds_recorder.xml"])
def test_fastdds_profile_holds_two_seconds_of_a_stalled_recorder(profile):
    namespace = {"dds": "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"}
    root = ElementTree.parse(graph.fastdds_profile_path(profile)).getroot()
    (shm,) = [
        d
        for d in root.iterfind(".//dds:transport_descriptor", namespace)
        if d.findtext("dds:type", namespaces=namespace) == "SHM"
    ]
    participant = root.find(".//dds:participant", namespace)
    assert participant.get("is_default_profile") == "true"
    used = [
        t.text for t in participant.iterfind(".//dds:userTransports/dds:transport_id", namespace)
    ]
    assert used == [shm.findtext("dds:transport_id", namespaces=namespace)]
    # every experiment topic reaches the recorder: at 1 kHz the 6 sample streams (robot x3,
    # command, target, offset) alone are 6,000 messages/s
    assert int(shm.findtext("dds:port_queue_capacity", namespaces=namespace)) >= 2 * 6 * 1000
    # a port whose reader has not run this long is dropped with its queue: the recorder's ports
    # wait longer than a 2 s hold, every other node's the default 1 s (restarts after SIGKILL)
    check_ms = shm.findtext("dds:healthy_check_timeout_ms", namespaces=namespace)
    if profile == "fastdds_recorder.xml":
        assert int(check_ms) > 2000
    else:
        assert check_ms is None
    # the sim bridge's 3 robot streams for 2 s at 500 Hz, >= 4 KiB a buffer (8 MiB overflowed)
    assert int(shm.findtext("dds:segment_size", namespaces=namespace)) >= 2 * 3 * 500 * 4096


SLEEPER = textwrap.dedent("""
    import signal, sys, time
    ignore_sigint = sys.argv[1] == "stubborn"
    signal.signal(signal.SIGINT, signal.SIG_IGN if ignore_sigint else lambda *a: sys.exit(0))
    print("ready", flush=True)
    while True:
        time.sleep(0.01)
""")


@pytest.mark.parametrize("behaviour, expected_code", [("polite", 0), ("stubborn", -15)])
def test_stop_lets_a_node_finalise_then_escalates(tmp_path, monkeypatch, behaviour, expected_code):
    script = tmp_path / "sleeper.py"
    script.write_text(SLEEPER)
    monkeypatch.setattr(
        graph, "node_command", lambda executable: [sys.executable, str(script), behaviour]
    )
    g = ProcessGraph([NodeSpec("recorder", "recorder")], tmp_path)
    process = g.start("recorder")
    for _ in range(500):  # the child has installed its handler once it printed
        if "ready" in process.log_path.read_text():
            break
        process.wait(0.01)
    with pytest.raises(RuntimeError, match="already running"):
        g.start("recorder")
    assert (
        process.stop(grace_s=1.0) == expected_code
    )  # SIGINT honoured, or SIGTERM after the grace
    assert g.exited() == {"recorder": expected_code}
