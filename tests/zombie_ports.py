"""Leave the Fast DDS ports that a killed process leaves behind, on a domain the caller chooses.

``leave_zombie_ports(domain_id, participants)``: a listener process with ``participants``
participants on the stock Fast DDS transport (512-entry port queues, 1 s health check) and a
writer process whose publisher matched all of them; the writer is SIGKILLed (it never closes the
listeners' ports it opened), then the listener exits normally. Its ports stay in ``/dev/shm``
with nobody using them: the next participants on that domain reopen them as they are.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from iiwa_common.shm_files import SHM_DIR, fastdds_file_groups, files_in_use

#: the child: ``listen N`` (N participants, each subscribed) or ``write N`` (waits for N matches)
CHILD = r"""
import sys, rclpy
from rclpy.context import Context
from std_msgs.msg import String
role, count = sys.argv[1], int(sys.argv[2])
contexts, nodes = [], []
for i in range(count if role == "listen" else 1):
    context = Context()
    rclpy.init(context=context)
    contexts.append(context)
    nodes.append(rclpy.create_node(f"zombie_{role}_{i}", context=context))
if role == "listen":
    subscriptions = [n.create_subscription(String, "/zombie", lambda m: None, 10) for n in nodes]
    print("ready", flush=True)
    sys.stdin.read()
    for node, context in zip(nodes, contexts):
        node.destroy_node()
        context.try_shutdown()
else:
    import time
    publisher = nodes[0].create_publisher(String, "/zombie", 10)
    while publisher.get_subscription_count() < count:
        time.sleep(0.05)
    publisher.publish(String(data="opened"))
    print("matched", flush=True)
    time.sleep(60)
"""

#: the ports of a domain: 7400 + 250 * domain + offsets below 250 (the RTPS well-known ports)
PORT_BASE, DOMAIN_GAIN = 7400, 250


def domain_port_files(domain_id: int, shm_dir: Path = SHM_DIR) -> list[Path]:
    """The port files of ``domain_id`` in ``shm_dir``."""
    first = PORT_BASE + DOMAIN_GAIN * domain_id
    return sorted(
        path
        for n in range(first, first + DOMAIN_GAIN)
        if (path := Path(shm_dir) / f"fastrtps_port{n}").exists()
    )


def leave_zombie_ports(domain_id: int, participants: int, age_s: float = 60.0) -> list[Path]:
    """Leave the stock ports of ``participants`` participants on ``domain_id``; their files.

    The files (with their mutex and lock files) are dated ``age_s`` back: left long ago. Fails if
    none is left unused.
    """
    env = {k: v for k, v in os.environ.items() if k != "FASTRTPS_DEFAULT_PROFILES_FILE"}
    env["ROS_DOMAIN_ID"] = str(domain_id)

    def child(role: str) -> subprocess.Popen:
        return subprocess.Popen(
            [sys.executable, "-c", CHILD, role, str(participants)],
            env=env,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )

    listener = child("listen")
    writer = None
    try:
        assert listener.stdout.readline().strip() == "ready"
        writer = child("write")
        assert writer.stdout.readline().strip() == "matched"
        writer.send_signal(signal.SIGKILL)
        writer.wait(timeout=10)
        listener.stdin.close()
        assert listener.wait(timeout=30) == 0
    finally:
        for process in (listener, writer):
            if process is not None and process.poll() is None:
                process.kill()
                process.wait()
    in_use = files_in_use() or set()
    zombies = [path for path in domain_port_files(domain_id) if str(path) not in in_use]
    assert zombies, f"no unused port left on domain {domain_id}"
    then = time.time() - age_s
    groups = fastdds_file_groups()
    for path in zombies:
        for file in groups.get(path.name, [path]):  # with its mutex and lock files
            os.utime(file, (then, then))
    return zombies
