"""The batching solver in a process of its own, behind the same small interface as `BatchSolver`.

Why: in one process the solver shares the interpreter lock with the ROS executor, the tuner and
the scene edits; under load (`bench load`, profiled) the node then runs on about one core of two
and its requests starve. The child process holds its own copy of the robot, the priors and the
collision world. Every scene change is forwarded in the order it was applied, through the same pipe
as the requests, so a request admitted after an edit is solved in that edit's scene (the versions
stay equal on both sides). Tuned posteriors cross once; requests then name them by a token.
Messages are pickled with the standard pickle (tensors by value, no shared-memory handles).
"""

from __future__ import annotations

import gc
import itertools
import logging
import multiprocessing
import os
import pickle
import signal
import threading
import time
import weakref
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any

import torch

from mace_ros.errors import MaceError
from mace_ros.ik.budget import StageCosts
from mace_ros.ik.solver import SceneModel, SolveOptions, SolveRequest, SolveResult

log = logging.getLogger(__name__)

POSTERIORS_KEPT = 64  # tuned models the child keeps (the parent's cache holds fewer)
AWAKE_S = 0.02  # how long the child polls for the next request before it sleeps


@dataclass(frozen=True)
class EngineSpec:
    """What the child builds its copy of the engine from (the same the node builds its own from)."""

    robot_config: str
    base_link: str
    tip_link: str
    device: str
    prior: str
    pose_prior: str | None
    precision: str
    padding: float
    options: SolveOptions
    torch_threads: int = 1
    cpus: tuple[int, ...] = ()  # the CPUs the child runs on (see `split_cpus`); empty: wherever the parent may


def split_cpus(setting: str, available: set[int] | frozenset[int]) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """(solver process CPUs, node CPUs) from the `solver_cpus` setting; ((), ()) pins nothing.

    'auto': with two CPUs or more, the highest is the solver's alone and the node keeps the rest.
    Why: measured on 2 cores (`bench load`), a solver that shares its core with the executor and the
    clients runs its small matmuls ~3x slower (cold caches after every switch) and a core that
    sleeps between requests wakes slowly. 'none': no pinning. 'a,b,...': those CPUs, which must be
    available and leave the node at least one.
    """
    setting = setting.strip().lower()
    cpus = sorted(available)
    if setting == "none" or (setting == "auto" and len(cpus) < 2):
        return (), ()
    if setting == "auto":
        return (cpus[-1],), tuple(cpus[:-1])
    try:
        chosen = sorted({int(part) for part in setting.split(",")})
    except ValueError:
        raise MaceError(f"solver_cpus must be 'auto', 'none' or CPU numbers such as '3' or '2,3', got {setting!r}") from None
    rest = tuple(c for c in cpus if c not in chosen)
    if not set(chosen) <= set(cpus) or not rest:
        raise MaceError(f"solver_cpus {setting!r} must name CPUs of {cpus} and leave the node at least one")
    return tuple(chosen), rest


def pin_threads(cpus: tuple[int, ...]) -> None:
    """Run every thread of this process (and those it starts later) on `cpus`."""
    for tid in os.listdir("/proc/self/task"):
        try:
            os.sched_setaffinity(int(tid), cpus)
        except (ProcessLookupError, PermissionError):  # a thread that just ended; a sandbox that forbids it
            pass


# The tensor fields of what crosses the pipe, sent as numpy arrays: a pickled tensor costs ~0.2 ms
# each way (torch's own storage serialisation), an array a few microseconds.
REQUEST_TENSORS = ("target", "seed_q", "rotation")
RESULT_TENSORS = ("solutions", "errors", "orientation_errors")


def _numpy_fields(value: Any, names: tuple[str, ...]) -> Any:
    return replace(value, **{n: getattr(value, n).cpu().numpy() for n in names if getattr(value, n) is not None})


def _tensor_fields(value: Any, names: tuple[str, ...]) -> Any:
    return replace(value, **{n: torch.from_numpy(getattr(value, n)) for n in names if getattr(value, n) is not None})


class SolverProcessError(MaceError):
    """The solver process is gone; requests cannot be solved."""


class SolverProcess:
    """A `BatchSolver` in a child process, one member of a `SolverPool` (which the service steps):
    `admit_many` sends requests, whose answers arrive through `on_done` in a reader thread; scene edits go
    through `apply`, `clear` and `set_padding`, in the order they were made."""

    def __init__(self, spec: EngineSpec, wake: threading.Event):
        """Start the child; `wait_ready` then waits for its engine (a pool starts its members together).
        `wake` is set on each answer and failure (the pool's members share one)."""
        context = multiprocessing.get_context("spawn")  # no fork after threads and DDS have started
        self._conn, child = context.Pipe()
        self._process = context.Process(target=_serve, args=(child, spec), name="mace-solver-process", daemon=True)
        self._process.start()
        child.close()
        self._options = spec.options
        self._send_lock = threading.Lock()
        self._ids = itertools.count()
        self._pending: dict[int, Callable[[SolveResult], None]] = {}
        self._pending_lock = threading.Lock()
        self._wake = wake
        self._tokens: weakref.WeakKeyDictionary[Any, int] = weakref.WeakKeyDictionary()
        self._dead: str = ""  # why the process is gone, for good
        self._failure: str = ""  # a failure the process reported, raised once by the next `step`
        self._reader: threading.Thread | None = None

    def wait_ready(self, timeout_s: float) -> None:
        """Wait for the child's engine; raise SolverProcessError (the child killed) if it failed."""
        if not self._conn.poll(timeout_s):
            self._process.kill()
            raise SolverProcessError(f"the solver process did not start within {timeout_s:.0f} s")
        try:
            kind, *rest = pickle.loads(self._conn.recv_bytes())
        except EOFError:  # e.g. a main module that starts the node again when imported (see multiprocessing's "spawn")
            raise SolverProcessError(f"the solver process exited at start (code {self._process.exitcode})") from None
        if kind != "ready":
            raise SolverProcessError(f"the solver process failed to start: {rest[0]}")
        self._reader = threading.Thread(target=self._read, name="mace-solver-process-reader", daemon=True)
        self._reader.start()

    @property
    def dead(self) -> str:
        """Why the process is gone ("" while it runs)."""
        return self._dead

    def take_failure(self) -> str:
        """The failure the process reported since the last call ("" if none)."""
        failure, self._failure = self._failure, ""
        return failure

    # ---- the BatchSolver interface ------------------------------------------------------------
    @property
    def active(self) -> int:
        with self._pending_lock:
            return len(self._pending)

    @property
    def options(self) -> SolveOptions:
        return self._options

    @options.setter
    def options(self, options: SolveOptions) -> None:
        self._options = options
        self._send("options", options)

    def admit_many(self, requests: Sequence[tuple[SolveRequest, Callable[[SolveResult], None]]]) -> list[int]:
        """Send the requests in one message (their tuned posteriors first, once each); their ids, for `cancel`."""
        if self._dead:
            raise SolverProcessError(self._dead)
        sent = []
        for request, on_done in requests:
            token = None
            if request.model is not None:
                token = self._tokens.get(request.model)
                if token is None:
                    token = next(self._ids)
                    self._send("posterior", token, request.model)
                    self._tokens[request.model] = token
            rid = next(self._ids)
            with self._pending_lock:
                self._pending[rid] = on_done
            # The deadline travels as a time (CLOCK_MONOTONIC is the machine's, the same in both processes).
            sent.append((rid, _numpy_fields(replace(request, model=None), REQUEST_TENSORS), token))
        self._send("admit", sent)
        return [rid for rid, _, _ in sent]

    def cancel(self, rid: int) -> None:
        """Stop solving a request another member answered (its answer then comes back, and is ignored)."""
        if not self._dead:
            try:
                self._send("cancel", rid)
            except SolverProcessError:
                pass

    def abandon(self) -> None:
        """Forget every request in flight (after a failure; the caller answers them)."""
        with self._pending_lock:
            self._pending.clear()

    # ---- the scene, mirrored ------------------------------------------------------------------
    def apply(self, edits: Sequence) -> None:
        self._forward("apply", list(edits))

    def clear(self) -> None:
        self._forward("clear")

    def set_padding(self, padding: float) -> None:
        self._forward("padding", padding)

    def set_scene_model(self, scene_model: SceneModel) -> None:
        """Serve its scene version's requests from it (sent once: the weights travel with it)."""
        self._forward("scene_model", scene_model)

    def close(self) -> None:
        try:
            self._send("close")
        except (OSError, SolverProcessError):
            pass
        self._process.join(timeout=10 if self._reader is not None else 0)
        if self._process.is_alive():
            self._process.kill()
        self._conn.close()

    # ---- plumbing -----------------------------------------------------------------------------
    def _forward(self, *message) -> None:
        """A scene change for the child: with the child gone there is nothing to keep in step (requests
        report that it is gone), so the service's own scene edits go on."""
        if not self._dead:
            try:
                self._send(*message)
            except SolverProcessError:
                pass

    def _send(self, *message) -> None:
        data = pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL)
        with self._send_lock:
            try:
                self._conn.send_bytes(data)
            except (OSError, ValueError) as error:
                self._dead = self._dead or f"the solver process is gone ({error})"
                raise SolverProcessError(self._dead) from None

    def _read(self) -> None:
        while True:
            try:
                kind, payload = pickle.loads(self._conn.recv_bytes())
            except (EOFError, OSError):
                self._dead = self._dead or "the solver process exited"
                self._wake.set()
                return
            if kind == "done":  # one round of answers: [(rid, result), ...]
                with self._pending_lock:
                    callbacks = [(self._pending.pop(rid, None), result) for rid, result in payload]
                for on_done, result in callbacks:
                    if on_done is None:
                        continue
                    try:
                        on_done(_tensor_fields(result, RESULT_TENSORS))
                    except Exception:  # the reader must live on
                        log.exception("a solve's done callback failed")
            elif kind == "error":
                rids, why = payload
                with self._pending_lock:
                    for rid in rids:
                        self._pending.pop(rid, None)
                log.error("the solver process failed: %s", why)
                self._failure = f"the solver process failed: {why}"
            self._wake.set()


def _serve(conn, spec: EngineSpec) -> None:
    """The child: build the engine, then take messages and step the solver in between."""
    # Ctrl-C (or a SIGINT to the process group) is the node's to handle: the child stops when the
    # node closes it or, the node gone, when the pipe does.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if spec.cpus:
        pin_threads(spec.cpus)
    try:
        from mace_ros.ik.solver import BatchSolver
        from mace_ros.prior.checkpoint import load_prior
        from mace_ros.world.collision import CollisionWorld
        from mace_ros.world.robot import RobotModel

        torch.set_num_threads(spec.torch_threads)
        robot = RobotModel.from_config(spec.robot_config, device=spec.device, base_link=spec.base_link, tip_link=spec.tip_link)
        compiled = spec.options.refine.compiled  # the node's compiled_kernels: the sampling pass's too
        prior = load_prior(spec.prior, robot.spec, device=spec.device).set_precision(spec.precision).set_compiled(compiled)
        pose_prior = (load_prior(spec.pose_prior, robot.spec, device=spec.device).set_precision(spec.precision).set_compiled(compiled)
                      if spec.pose_prior else None)
        world = CollisionWorld(robot, padding=spec.padding)
        answers: list[tuple[int, SolveResult]] = []  # one round's, sent together (`flush`)

        def flush() -> None:
            if answers:
                conn.send_bytes(pickle.dumps(("done", [(rid, _numpy_fields(result, RESULT_TENSORS)) for rid, result in answers]),
                                             protocol=pickle.HIGHEST_PROTOCOL))
                answers.clear()

        solver = BatchSolver(world, prior, spec.options, pose_prior=pose_prior, answered=flush)
        home = robot.tip_pose(torch.tensor([robot.spec.ready]))[0]
        for rotation in (None, home[:3, :3]):  # pay the one-off costs before the first request
            solver.admit(SolveRequest(home[:3, 3], time.monotonic() + 0.3, rotation=rotation))
            while solver.active:
                solver.step()
        solver.costs = StageCosts.defaults()  # the first calls' one-off costs are not what a stage, or a solve, costs
        gc.freeze()  # what start-up built lives as long as the process: a full collection no longer walks it (see node.main)
    except Exception as error:
        conn.send_bytes(pickle.dumps(("failed", f"{type(error).__name__}: {error}")))
        return
    conn.send_bytes(pickle.dumps(("ready",)))
    posteriors: OrderedDict[int, Any] = OrderedDict()

    jobs: dict[int, Any] = {}  # the requests being solved, by id (for "cancel")

    def answer(rid: int) -> Callable[[SolveResult], None]:
        def done(result: SolveResult) -> None:
            jobs.pop(rid, None)
            answers.append((rid, result))
        return done

    last_busy = time.monotonic()
    while True:
        if solver.active:
            last_busy = time.monotonic()
        # Between requests that come close together, stay awake (yielding to anything else runnable):
        # a core that sleeps wakes slowly here, and one request at a time took 16 instead of 24 ms.
        awake = not solver.active and time.monotonic() - last_busy < AWAKE_S
        if awake:
            os.sched_yield()
        wait = 0.0 if solver.active or awake else None
        while conn.poll(wait):
            wait = 0.0
            try:
                kind, *args = pickle.loads(conn.recv_bytes())
            except (EOFError, OSError):
                return
            try:
                if kind == "admit":
                    for rid, request, token in args[0]:
                        request = _tensor_fields(request, REQUEST_TENSORS)
                        job = solver.admit(replace(request, model=posteriors.get(token)), on_done=answer(rid))
                        if job.result is None:
                            jobs[rid] = job
                elif kind == "cancel":
                    if args[0] in jobs:
                        solver.cancel(jobs[args[0]])
                elif kind == "posterior":
                    token, model = args
                    posteriors[token] = model
                    while len(posteriors) > POSTERIORS_KEPT:
                        posteriors.popitem(last=False)
                elif kind == "apply":
                    world.apply(args[0])
                    world.scene.prepare()
                elif kind == "clear":
                    world.clear()
                    world.scene.prepare()
                elif kind == "padding":
                    world.set_padding(args[0])
                elif kind == "scene_model":
                    args[0].model.set_precision(spec.precision).set_compiled(compiled)
                    solver.set_scene_model(args[0])
                elif kind == "options":
                    solver.options = args[0]
                elif kind == "close":
                    world.close()
                    return
            except Exception as error:  # report it; the parent answers the request with the error
                rids = [entry[0] for entry in args[0]] if kind == "admit" else []
                conn.send_bytes(pickle.dumps(("error", (rids, f"{kind}: {type(error).__name__}: {error}"))))
        if solver.active:
            try:
                solver.step()
            except Exception as error:  # the parent answers what was in flight with the error
                solver.abandon()
                conn.send_bytes(pickle.dumps(("error", ([], f"step: {type(error).__name__}: {error}"))))
