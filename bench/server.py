"""`ik_server` as a subprocess, for benchmarks and end-to-end tests: started on loopback in a session
of its own, stopped with SIGINT to its process group, its output kept in a file."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import tempfile
from collections.abc import Iterator, Sequence

from mace_ros.paths import config_path, executable
from mace_ros.ros.client import IKClient

# Node arguments for clients that ask compute_ik for positions (the paper's mode; KDL's parameter name).
POSITION_ONLY = ("--ros-args", "-p", "position_only_ik:=true")


def arm_args(robot_name: str, server_args: Sequence[str] = ()) -> list[str]:
    """Node arguments for serving `robot_name` (its shipped config), after `server_args`."""
    ros_args = list(server_args) if "--ros-args" in server_args else ["--ros-args", *server_args]
    return [*ros_args, "-p", f"robot_config:={config_path(f'{robot_name}.yaml')}"]


class ServerProcess:
    """`ik_server` as a subprocess in its own session, on loopback, stopped with SIGINT to its group.

    `prefix` goes before the command, for a wrapper that execs it (`taskset -c 0` pins the node)."""

    def __init__(self, args: Sequence[str] = (), domain_id: int | None = None, prefix: Sequence[str] = ()):
        env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
        if domain_id is not None:
            env["ROS_DOMAIN_ID"] = str(domain_id)
        env.setdefault("ROS_DOMAIN_ID", str(os.getpid() % 100 + 1))
        os.environ.update(ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=env["ROS_DOMAIN_ID"])
        exe = executable("ik_server")
        command = [str(exe)] if exe is not None else [sys.executable, "-m", "mace_ros.ros.node"]
        self.log = tempfile.TemporaryFile(mode="w+")  # a file, not a pipe: a full pipe would block the node
        self.process = subprocess.Popen([*prefix, *command, *args], env=env, start_new_session=True,
                                        stdout=self.log, stderr=subprocess.STDOUT, text=True)

    def alive(self) -> bool:
        return self.process.poll() is None

    def stop(self) -> str:
        """Stop the server and return what it printed."""
        if self.alive():
            os.killpg(self.process.pid, signal.SIGINT)
            try:
                self.process.wait(timeout=15)
            except subprocess.TimeoutExpired:
                os.killpg(self.process.pid, signal.SIGKILL)
        self.log.seek(0)
        return self.log.read()


@contextlib.contextmanager
def running_server(args: Sequence[str] = (), prefix: Sequence[str] = ()) -> Iterator[tuple[ServerProcess, IKClient]]:
    """`ik_server` as a subprocess (behind `prefix`, see ServerProcess) and a client connected to it; if
    the node does not come up, what it printed is shown. The process is stopped on leaving, however the
    block ends (a node left running on the domain answers the next run's calls); `proc.stop()` after that
    still returns its log, and a caller may stop it sooner."""
    proc = ServerProcess(args, prefix=prefix)
    try:
        client = IKClient(timeout=90)
    except Exception:
        print(proc.stop())
        raise
    try:
        yield proc, client
    finally:
        client.close()
        proc.stop()
