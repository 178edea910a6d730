"""Every `ros2 ...` line of README.md and docs/*.md, sent to a running node the way the real ros2 CLI sends it.

The lines are taken from the ```bash blocks of README.md, then of docs/*.md by file name, each file top to
bottom, and sent in that order (a later line may rely on what an earlier one did, e.g. a wall added before
a tune that needs it). The ```python block of each of these files (one at most) runs as written.

There is no ros2cli on PyPI, so each line is parsed here and its message built with the CLI's rules:
the type imported by its name (`pkg/srv/Name`), the quoted argument read with `yaml.safe_load`,
the request filled field by field as `rosidl_runtime_py.set_message_fields` (Jazzy) does, and
`ros2 param set` values typed with `rclpy.parameter.get_parameter_value` (what ros2param uses).
`rosidl_runtime_py` is not on PyPI either, so `set_fields` below follows its rules (see there).
Each command's documented effect is then checked through the node.
"""

from __future__ import annotations

import array
import ast
import importlib
import os
import re
import shlex
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy
import pytest
import rclpy.duration
import yaml
from builtin_interfaces.msg import Duration
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.srv import GetParameters, SetParameters
from rclpy.parameter import get_parameter_value, parameter_value_to_python
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosidl_parser.definition import AbstractNestedType, NamespacedType

from bench.oracle import Oracle
from bench.server import running_server
from mace_ros.ros.action_client import LockedActionClient
from mace_ros.ros.client import IKClient
from mace_ros.world.shapes import AttachedObject, Obstacle, Pose, Primitive
from mace_ros_interfaces.msg import IKSolutions
from moveit_msgs.msg import MoveItErrorCodes

pytestmark = [pytest.mark.node, pytest.mark.timeout(120)]
ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
FENCE = re.compile(r"```(\w*)\n(.*?)```", re.S)
NODE = "/mace_ik_server"
SUCCEEDED = 4
# A point inside the README's wall (a 0.02 x 0.8 x 0.4 box centred at (0.4, 0, 0.2)).
IN_WALL = (0.4, 0.0, 0.2)
IN_CRATE = (0.5, -0.4, 0.15)  # the README's planning-scene crate
HANDLED = {("service", "call"), ("topic", "pub"), ("topic", "echo"), ("action", "send_goal"), ("param", "set"), ("run", None)}


# ---- the documents' commands, as a shell would split them ---------------------------------------
def doc_files() -> list[Path]:
    """README.md, then docs/*.md by name: the order in which their commands are sent."""
    return [README, *sorted((ROOT / "docs").glob("*.md"))]


def fenced_blocks(path: Path, language: str | None = None) -> list[str]:
    """The bodies of `path`'s fenced code blocks (only those tagged `language`, if given)."""
    return [body for lang, body in FENCE.findall(path.read_text()) if language is None or lang == language]


def python_files() -> list[Path]:
    return [path for path in doc_files() if fenced_blocks(path, "python")]


def _split_comment(line: str) -> tuple[str, str]:
    """Split off a trailing shell comment: an unquoted `#` at the start of a word."""
    quote = None
    for i, ch in enumerate(line):
        if quote:
            quote = None if ch == quote else quote
        elif ch in "'\"":
            quote = ch
        elif ch == "#" and (i == 0 or line[i - 1].isspace()):
            return line[:i].rstrip(), line[i + 1:].strip()
    return line, ""


def readme_commands() -> list[tuple[list[str], str]]:
    """(argv, trailing comment) of every `ros2 ...` line in the bash blocks of README.md and docs/*.md."""
    return commands_in(*doc_files())


def commands_in(*paths: Path) -> list[tuple[list[str], str]]:
    """(argv, trailing comment) of every `ros2 ...` line in the bash blocks of `paths`, in order."""
    commands = []
    for block in (block for path in paths for block in fenced_blocks(path, "bash")):
        for line in re.sub(r"\\\n", " ", block).splitlines():  # backslash continuations
            code, comment = _split_comment(line.strip())
            if code.startswith("ros2 "):
                commands.append((shlex.split(code), comment))
            elif "&& ros2 " in code:  # e.g. `colcon build ... && source install/setup.bash`
                commands.append((shlex.split(code[code.index("&& ros2 ") + 3:]), comment))
    return commands


def _args(argv: list[str], flags: set[str]) -> tuple[list[str], set[str]]:
    """Positional arguments and the flags given (only flags that take no value appear in the README)."""
    given = {a for a in argv if a.startswith("-")}
    assert given <= flags, f"{argv}: options {given - flags} are not handled here"
    return [a for a in argv if not a.startswith("-")], given


# ---- ros2cli's semantics ------------------------------------------------------------------------
def import_type(name: str):
    """`pkg/msg/Name`, `pkg/srv/Name`, `pkg/action/Name` as rosidl_runtime_py.utilities imports them."""
    package, kind, leaf = name.split("/")
    return getattr(importlib.import_module(f"{package}.{kind}"), leaf)


def set_fields(msg, values) -> None:
    """rosidl_runtime_py.set_message_fields (Jazzy), without the header/time expansions the verbs used here leave off.

    For each key: an `array.array` field is rebuilt with its typecode, a numpy field with its dtype; a value
    already of the field's Python type is taken as it is; anything else goes through the field type's
    constructor (so YAML `1` for a `byte` field becomes `bytes(1)`, i.e. b'\\x00'; `!!binary AQ==` is already
    bytes), and a message field whose constructor refuses the value is filled recursively from it. Elements of
    a sequence of messages are filled recursively too.
    """
    if not hasattr(values, "items"):
        raise TypeError(f"Value '{values}' is expected to be a dictionary but is a {type(values).__name__}")
    slot_types = dict(zip(msg.get_fields_and_field_types(), msg.SLOT_TYPES))
    for name, given in values.items():
        field = getattr(msg, name)
        field_type = type(field)
        if field_type is array.array:
            value = array.array(field.typecode, given)
        elif field_type is numpy.ndarray:
            value = numpy.array(given, dtype=field.dtype)
        elif type(given) is field_type:
            value = given
        else:
            try:
                value = field_type(given)
            except TypeError:
                value = field_type()
                set_fields(value, given)
        rosidl_type = slot_types[name]
        if isinstance(rosidl_type, AbstractNestedType) and isinstance(rosidl_type.value_type, NamespacedType):
            element = getattr(importlib.import_module(".".join(rosidl_type.value_type.namespaces)), rosidl_type.value_type.name)
            for i in range(len(value)):
                sub = element()
                set_fields(sub, value[i])
                value[i] = sub
        setattr(msg, name, value)


def cli_message(type_name: str, values: str | None, part: str | None = None):
    """The message the CLI builds from `values` (default '{}'), of `type_name` or its `part` (Request, Goal)."""
    cls = import_type(type_name)
    msg = getattr(cls, part)() if part else cls()
    loaded = yaml.safe_load(values if values is not None else "{}")
    set_fields(msg, loaded)
    return cls, msg


# ---- the running node ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def server():
    with running_server() as (proc, client):
        yield proc, client
    print(proc.stop()[-3000:])


def wait(future, timeout: float = 30.0):
    done = threading.Event()
    future.add_done_callback(lambda _: done.set())
    assert done.wait(timeout), "no answer in time"
    return future.result()


def wait_for(predicate, timeout: float = 10.0, period: float = 0.02) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, "condition not reached in time"
        time.sleep(period)


class Cli:
    """What each verb does with its arguments, on the test's node (the CLI makes one node per command)."""

    def __init__(self, client: IKClient):
        self.client = client
        self.node = client.node
        self.echoed: dict[str, list] = {}

    def service_call(self, argv, edit=None):
        """The request the CLI sends for `argv` (changed by `edit(request)` if given) and the answer."""
        (name, type_name, *values), _ = _args(argv, set())
        cls, request = cli_message(type_name, values[0] if values else None, "Request")
        if edit is not None:
            edit(request)
        service = self.node.create_client(cls, name)
        try:
            assert service.wait_for_service(timeout_sec=10), f"service {name} not available"
            return request, wait(service.call_async(request))
        finally:
            self.node.destroy_client(service)

    def topic_pub(self, argv):
        (name, type_name, *values), flags = _args(argv, {"--once", "-1"})
        assert flags, "the README publishes once"
        cls, msg = cli_message(type_name, values[0] if values else None)
        # ros2 topic pub's default QoS (reliable, transient local, depth 1); with --once it waits for a subscriber.
        pub = self.node.create_publisher(cls, name, QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                                                               durability=DurabilityPolicy.TRANSIENT_LOCAL))
        wait_for(lambda: pub.get_subscription_count() >= 1)
        pub.publish(msg)
        # The CLI then stays up for --keep-alive (0.1 s) so the message gets out; here, until the
        # subscribers have acknowledged it (reliable), a condition rather than a guessed delay.
        assert pub.wait_for_all_acked(rclpy.duration.Duration(seconds=30)), f"{name}: the message was not acknowledged"
        self.node.destroy_publisher(pub)
        return msg

    def topic_echo(self, argv):
        (name,), _ = _args(argv, set())
        wait_for(lambda: any(n == name for n, _ in self.node.get_topic_names_and_types()))
        (type_name,) = dict(self.node.get_topic_names_and_types())[name]
        cls = import_type(type_name)
        # echo adapts its QoS to the publishers: this one is reliable and transient local.
        publishers = self.node.get_publishers_info_by_topic(name)
        assert publishers and all(p.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in publishers)
        received = self.echoed.setdefault(name, [])
        self.node.create_subscription(cls, name, received.append, QoSProfile(
            depth=10, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL))
        return cls, received

    def action_send_goal(self, argv):
        (name, type_name, values), flags = _args(argv, {"--feedback", "-f"})
        cls, goal = cli_message(type_name, values, "Goal")
        action = LockedActionClient(self.node, cls, name)  # rclpy 7.1 drops a goal response otherwise (ros2/rclpy#1123)
        feedback = []
        try:
            assert action.wait_for_server(timeout_sec=10)
            handle = wait(action.send_goal_async(goal, feedback_callback=lambda m: feedback.append(m.feedback) if flags else None))
            if not handle.accepted:
                return goal, False, None, None, feedback
            outcome = wait(handle.get_result_async(), 60)
            return goal, True, outcome.status, outcome.result, feedback
        finally:
            action.destroy()

    def param_set(self, argv):
        """`ros2 param set NODE NAME VALUE`: what it prints (ros2param's set verb, one pair)."""
        node_name, name, value = argv  # no options in the README's lines (a value like -1.0 is positional)
        request = SetParameters.Request(parameters=[ParameterMsg(name=name, value=get_parameter_value(value))])
        service = self.node.create_client(SetParameters, f"{node_name}/set_parameters")
        try:
            assert service.wait_for_service(timeout_sec=10)
            (result,) = wait(service.call_async(request)).results
        finally:
            self.node.destroy_client(service)
        if result.successful:
            return "Set parameter successful" + (": " + result.reason if result.reason else "")
        return "Setting parameter failed" + (": " + result.reason if result.reason else "")

    def get_param(self, name: str):
        service = self.node.create_client(GetParameters, f"{NODE}/get_parameters")
        try:
            assert service.wait_for_service(timeout_sec=10)
            (value,) = wait(service.call_async(GetParameters.Request(names=[name]))).values
        finally:
            self.node.destroy_client(service)
        return parameter_value_to_python(value)


def verb(argv):
    return (argv[1], argv[2] if argv[1] != "run" else None)


def target(argv) -> str:
    """The service, topic, action or node a line names: its first positional argument after the verb."""
    return next(a for a in argv[3:] if not a.startswith("-"))


def answered_readme_call(cli: Cli, argv, set_timeout, tries: int = 3):
    """Send a README IK line as written, up to `tries` times, and return (its request, the answer).

    The README's lines ask for 0.1 s. Whether that suffices on this machine, now, is a latency target
    (`mace-ros bench`), not what this test checks: each miss must be an honest one (NO_IK_SOLUTION or
    TIMED_OUT, never another code), and if every try missed, the same request with a 10 s timeout
    (`set_timeout(request, duration)`) must succeed, so the answer itself is always judged.
    """
    written = None
    for _ in range(tries):
        request, r = cli.service_call(argv)
        written = request if written is None else written
        if r.error_code.val == MoveItErrorCodes.SUCCESS:
            return written, r
        assert r.error_code.val in (MoveItErrorCodes.NO_IK_SOLUTION, MoveItErrorCodes.TIMED_OUT), r.error_code
    print(f"{tries} misses at the README's timeout ({r.error_code.message}); asking again with 10 s")
    _, r = cli.service_call(argv, edit=lambda request: set_timeout(request, Duration(sec=10)))
    return written, r


def test_every_readme_ros2_line_is_covered():
    # ros2 lines live in ```bash blocks only, where readme_commands() finds them
    for path in doc_files():
        for lang, body in FENCE.findall(path.read_text()):
            stray = [line for line in body.splitlines() if re.match(r"\s*(\$\s*)?ros2\s", line)]
            assert lang == "bash" or not stray, f"{path.name}: ros2 lines in a ```{lang} block are not checked: {stray}"
        assert len(fenced_blocks(path, "python")) <= 1, f"{path.name}: one ```python block per file, at most"
    assert fenced_blocks(README, "python"), "the README shows a Python client"
    commands = readme_commands()
    assert any(verb(argv) == ("service", "call") and target(argv) == "/compute_ik"
               for argv, _ in commands_in(README)), "the README calls compute_ik with the CLI"
    found = {verb(argv) for argv, _ in commands}
    assert found <= HANDLED, f"ros2 verbs in README.md or docs/ not checked here: {found - HANDLED}"
    assert {("service", "call"), ("topic", "pub"), ("action", "send_goal"), ("param", "set")} <= found
    # every message argument is YAML the CLI accepts, and fills its type
    for argv, _ in commands:
        if verb(argv) in {("service", "call"), ("topic", "pub"), ("action", "send_goal")}:
            positional = [a for a in argv[3:] if not a.startswith("-")]
            part = {"service": "Request", "action": "Goal"}.get(argv[1])
            cli_message(positional[1], positional[2] if len(positional) > 2 else None, part)


def test_cli_byte_semantics():
    """Why the README writes `operation: !!binary AQ==`: the CLI turns YAML `1` into bytes(1) == b'\\x00' (ADD)."""
    _, plain = cli_message("moveit_msgs/msg/CollisionObject", "{operation: 1}")
    _, binary = cli_message("moveit_msgs/msg/CollisionObject", "{operation: !!binary AQ==}")
    assert plain.operation == b"\x00" and binary.operation == b"\x01"


def test_readme_ros2_install_lines(server):
    proc, client = server
    cli = Cli(client)
    assert client.clear().success
    lines = [argv for argv, _ in readme_commands() if verb(argv) in {("service", "call"), ("topic", "pub"), ("topic", "echo"), ("action", "send_goal")}]
    by_target = {}
    for argv in lines:
        by_target.setdefault(target(argv), argv)

    def blocked():
        r = client.compute_ik(IN_WALL, timeout=0.3)
        return r.error_code.val == MoveItErrorCodes.NO_IK_SOLUTION and "inside obstacle 'wall'" in r.error_code.message

    echoed, before = None, 0
    for argv in lines:
        kind, name = verb(argv), target(argv)
        if kind == ("service", "call") and name == "/compute_ik":
            request, r = answered_readme_call(cli, argv[3:], lambda req, d: setattr(req.ik_request, "timeout", d))
            pose = request.ik_request.pose_stamped.pose
            assert pose.position.x == 0.5 and request.ik_request.timeout.nanosec == 100_000_000
            assert (pose.orientation.x, pose.orientation.w) == (1.0, 0.0)  # the hand pointing down
            assert r.error_code.val == MoveItErrorCodes.SUCCESS, r.error_code.message
            q = list(r.solution.joint_state.position)
            assert len(q) == 7 and Oracle().valid_pose_one(q, [0.5, 0.1, 0.4], [1.0, 0.0, 0.0, 0.0]), r.error_code.message
        elif kind == ("service", "call") and name.endswith("/sample_ik"):
            # No timeout in the README: the node's default_timeout, 0.1 s.
            request, r = answered_readme_call(cli, argv[3:], lambda req, d: setattr(req, "timeout", d))
            assert request.num_solutions == 8 and request.use_tuned and request.avoid_collisions
            assert r.error_code.val == MoveItErrorCodes.SUCCESS, r.error_code.message
            assert 1 <= len(r.solutions) <= 8
            if request.full_pose:
                assert len(r.orientation_errors) == len(r.solutions)
                assert all(Oracle().valid_pose_one(list(js.position), [0.5, 0.1, 0.4], [1.0, 0.0, 0.0, 0.0]) for js in r.solutions)
            else:
                assert not r.orientation_errors
        elif kind == ("service", "call") and name.endswith("/compute_ik_batch"):
            request, r = cli.service_call(argv[3:])
            assert len(request.ik_requests) == 2 and request.timeout.sec == 1
            assert [c.val for c in r.error_codes] == [MoveItErrorCodes.SUCCESS] * 2, [c.message for c in r.error_codes]
            for ik, state in zip(request.ik_requests, r.solutions):
                p = ik.pose_stamped.pose.position
                assert Oracle().valid_pose_one(list(state.joint_state.position), [p.x, p.y, p.z], [1.0, 0.0, 0.0, 0.0])
        elif kind == ("topic", "pub") and name == "/collision_object":
            v0 = client.scene_version()
            msg = cli.topic_pub(argv[3:])
            assert msg.operation == b"\x00" and msg.id == "wall"  # ADD
            wait_for(lambda: client.scene_version() == v0 + 1)
            assert blocked(), "the wall is not in the scene"
        elif kind == ("service", "call") and name.endswith("/apply_collision_objects"):
            assert blocked()
            v0 = client.scene_version()
            request, r = cli.service_call(argv[3:])
            assert request.objects[0].operation == b"\x01"  # REMOVE
            assert r.success, r.message
            assert r.scene_version == v0 + 1 and not blocked(), "the wall was not removed"
        elif kind == ("service", "call") and name.endswith("/clear_scene"):
            cli.topic_pub(by_target["/collision_object"][3:])  # put the wall back, so there is something to clear
            wait_for(blocked)
            v0 = client.scene_version()
            _, r = cli.service_call(argv[3:])
            assert r.success, r.message
            assert client.scene_version() > v0 and not blocked(), "clear_scene left the wall"
        elif kind == ("topic", "pub") and name.endswith("/goal"):
            echoed = cli.topic_echo(by_target[f"{NODE}/solutions"][3:]) if f"{NODE}/solutions" in by_target else None
            before = len(echoed[1]) if echoed else 0
            msg = cli.topic_pub(argv[3:])
            assert msg.header.frame_id == "panda_link0" and msg.point.x == 0.6
        elif kind == ("topic", "pub") and name.endswith("/pose_goal"):
            assert echoed, "the README echoes ~/solutions before the pose goal"
            before = len(echoed[1])
            msg = cli.topic_pub(argv[3:])
            assert msg.pose.orientation.x == 1.0 and msg.pose.orientation.w == 0.0
            wait_for(lambda: any(m.full_pose for m in echoed[1][before:]), timeout=30)
            last = next(m for m in echoed[1][before:] if m.full_pose)
            assert last.solutions and all(Oracle().valid_pose_one(list(js.position), [0.6, 0.0, 0.25], [1.0, 0.0, 0.0, 0.0])
                                          for js in last.solutions)
        elif kind == ("topic", "echo"):
            cls, received = echoed if echoed else cli.topic_echo(argv[3:])
            assert cls is IKSolutions
            wait_for(lambda: len(received) > before, timeout=30)  # the goal job's verified solutions
            last = received[-1]
            assert len(last.solutions) > 0 and abs(last.target.x - 0.6) < 1e-6  # the node keeps targets in float32
        elif kind == ("topic", "pub") and name == "/planning_scene":
            msg = cli.topic_pub(argv[3:])
            (crate,) = msg.world.collision_objects
            assert msg.is_diff and crate.id == "crate" and crate.operation == b"\x00"
            wait_for(lambda: "inside obstacle 'crate'" in client.compute_ik(IN_CRATE, timeout=0.3).error_code.message)
        elif kind == ("service", "call") and name == "/apply_planning_scene":
            request, r = cli.service_call(argv[3:])
            (held,) = request.scene.robot_state.attached_collision_objects
            assert held.link_name == "panda_hand" and held.object.id == "tool" and r.success
        elif kind == ("service", "call") and name == "/get_planning_scene":
            _, r = cli.service_call(argv[3:])
            assert [o.id for o in r.scene.world.collision_objects] == ["crate"]
            held = r.scene.robot_state.attached_collision_objects
            assert [(a.object.id, a.link_name, sorted(a.touch_links)) for a in held] == [("tool", "panda_hand", ["panda_leftfinger", "panda_rightfinger"])]
            # Answers now keep the crate and the held tool clear: judged with both by the oracle.
            tool = Obstacle("tool", Pose((0.0, 0.0, 0.15)), (Primitive("box", (0.03, 0.03, 0.2)),))
            crate = Obstacle("crate", Pose((0.5, -0.4, 0.15)), (Primitive("box", (0.2, 0.2, 0.3)),))
            oracle = Oracle([crate], attached=[AttachedObject("panda_hand", tool, frozenset(held[0].touch_links))])
            goal = (0.5, -0.2, 0.5)
            r = client.compute_ik(goal, timeout=0.5, orientation=(1.0, 0.0, 0.0, 0.0))
            assert r.error_code.val == MoveItErrorCodes.SUCCESS, r.error_code.message
            assert oracle.valid_pose_one(list(r.solution.joint_state.position), goal, [1.0, 0.0, 0.0, 0.0])
        elif kind == ("action", "send_goal") and name.endswith("/tune_scene"):
            assert blocked(), "the README tunes the scene while the wall stands"
            goal, accepted, status, result, feedback = cli.action_send_goal(argv[3:])
            assert goal.time_budget.sec == 2 and goal.region_min.x < goal.region_max.x and not goal.full_pose
            assert accepted and status == SUCCEEDED and result.error_code.val == MoveItErrorCodes.SUCCESS, result.error_code.message
            assert result.iterations >= 1 and 1 <= len(feedback) <= 5 and 0 <= result.success_after <= 1
        elif kind == ("action", "send_goal"):
            goal, accepted, status, result, feedback = cli.action_send_goal(argv[3:])
            assert goal.time_budget.sec == 3 and goal.target_success_rate == 0.95
            assert not goal.full_pose or (goal.orientation.x, goal.orientation.w) == (1.0, 0.0)
            assert accepted, "Goal was rejected."
            assert status == SUCCEEDED and result.error_code.val in (MoveItErrorCodes.SUCCESS, MoveItErrorCodes.TIMED_OUT), result.error_code.message
            assert feedback and result.iterations == len(feedback)
        else:
            pytest.fail(f"no check for README line {shlex.join(argv)}")
    assert proc.alive()


@pytest.mark.parametrize("path", python_files(), ids=lambda path: path.name)
def test_readme_python_client(server, path):
    """A document's Python snippet (a MoveIt client's compute_ik, moveit_msgs only) runs as written."""
    (snippet,) = fenced_blocks(path, "python")

    def run(code: str) -> str:
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=dict(os.environ))
        assert out.returncode == 0, out.stdout + out.stderr
        assert ("'panda_joint1':" in out.stdout) != ("no IK solution:" in out.stdout), out.stdout  # one branch or the other
        return out.stdout

    # As answered_readme_call: its 0.1 s may not suffice on a busy machine (a bench's matter); a miss
    # takes the snippet's other branch, and after three the snippet runs once with a 10 s timeout.
    for _ in range(3):
        printed = run(snippet)
        if "'panda_joint1':" in printed:
            break
    else:
        timeout_line = "ik.timeout.nanosec = 100_000_000"
        assert timeout_line in snippet
        printed = run(snippet.replace(timeout_line, "ik.timeout.sec = 10"))
    assert "'panda_joint1':" in printed and "no IK solution" not in printed, printed
    answer = ast.literal_eval(printed.strip().splitlines()[-1])  # the dict the snippet prints
    q = [answer[f"panda_joint{i}"] for i in range(1, 8)]
    assert Oracle().valid_pose_one(q, [0.5, 0.1, 0.4], [1.0, 0.0, 0.0, 0.0]), printed


def test_readme_param_set_lines(server):
    proc, client = server
    cli = Cli(client)
    lines = [(argv, comment) for argv, comment in readme_commands() if verb(argv) == ("param", "set")]
    assert len(lines) >= 4
    for argv, comment in lines:
        node_name, name, value = argv[3:6]
        assert node_name == NODE
        before = cli.get_param(name)
        printed = cli.param_set(argv[3:])
        if comment:  # the README says what it prints; `(...)` elides the rest of the line
            expected = re.escape(comment).replace(re.escape("(...)"), r"\(.+")
            assert re.fullmatch(expected, printed), (printed, comment)
            assert cli.get_param(name) == before, f"{name} changed though refused"
        else:
            assert printed == "Set parameter successful", printed
            assert cli.get_param(name) == parameter_value_to_python(get_parameter_value(value))
    # the effects: max_solutions 64 now bounds num_solutions
    if any(argv[4:6] == ["max_solutions", "64"] for argv, _ in lines):
        r = client.sample_ik((0.5, 0.1, 0.4), num_solutions=65, timeout=0.1)
        assert r.error_code.val == MoveItErrorCodes.FAILURE and "[1, 64]" in r.error_code.message, r.error_code.message
    # the README's note: a double parameter needs a decimal point
    assert cli.param_set([NODE, "collision_padding", "1"]).startswith("Setting parameter failed")
    assert proc.alive()
