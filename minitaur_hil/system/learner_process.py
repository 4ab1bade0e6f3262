"""The learner in a process of its own, so that `train` collects the next episode while SAC trains on the last.

pybullet holds the GIL while it steps, so a learner thread would mostly wait for it; a child process gets a core
of its own. The trainer (the parent) keeps the robot, the recorder and the operator flow; the child keeps the
:class:`~minitaur_hil.system.learner.Learner` (durable replay, updates, metrics, checkpoints, policy files).
They speak msgpack with raw arrays (``system.wire``) over a pipe, never pickle; every reply names its request.

The overlapped schedule, per episode k::

    parent:  collect k (W_{k-2}) │ store k │ wait(train ≤ k-1) → W_{k-1} │ ingest k │ train ≤ k ─┐ collect k+1 (W_{k-1})
    child:   ...train on ≤ k-1 ──│─ fsync k ─────────────┘                │ + checkpoint │ ...

An episode is stored durably (fsynced) as soon as it is collected: the child answers a store between two
gradient steps of the training still running, so a crash of either process during that training loses no
episode. It enters the replay only once that training ends (so the training on k-1 samples the same buffer
whatever the timing), and the child checkpoints right then, before training on it: the agent then holds
exactly the weights the next episode runs. Updates stay UTD × the steps of the episodes ingested (never ahead
of the data); each episode runs the weights of the training that ended before it started, one episode behind
the strictly alternating (``--sync``) schedule, and records their version. A resumed run continues the same
schedule bit for bit: the training owed at the checkpoint runs again, then an episode stored after it is
ingested and trained on, in the order the uninterrupted run had.

Nothing waits on the child forever. The child counts its progress (each request it takes, each gradient step)
in a shared counter; every send and every wait for a reply ends once the child has shown no progress for
``learner_timeout_s`` (a training of any length moves the counter after each step; the start, which shows
none, gets :data:`START_TIMEOUT_S`). A child that misses it is killed and named in a :class:`LearnerHungError`;
the parent stores an episode the child did not acknowledge itself, so every episode collected is durable and
the run resumes. The parent only waits between episodes, with the robot parked by the episode's SafeStop.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import threading
import time
from collections.abc import Callable
from multiprocessing.connection import Connection
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, TypeVar

import numpy as np

from minitaur_hil.config import RobotConfig
from minitaur_hil.safety.operator import ignore_stop_signals
from minitaur_hil.system.config import TrainConfig
from minitaur_hil.system.rundir import RunDir
from minitaur_hil.system.spool import Inbox
from minitaur_hil.system.wire import WireError, pack, unpack

if TYPE_CHECKING:
    from minitaur_hil.system.learner import Learner

log = logging.getLogger(__name__)

__all__ = ["LearnerHungError", "LearnerProcess", "LearnerProcessError"]

START_TIMEOUT_S = 300.0  # importing torch and replaying a long run's durable replay on resume
_WATCH_S = 0.2  # how often a wait looks at the child's progress; a reply ends the wait at once
_REAP_S = 10.0  # for a killed child to be gone; longer only while it is stuck in the kernel (a dead disk)
_RESUME = (
    "continue the run with --resume (if this machine is that slow, raise learner_timeout_s in the --config "
    "file)"
)
T = TypeVar("T")


class LearnerProcessError(RuntimeError):
    """The learner process refused something or is gone; ``exit_code`` as the CLI should use it."""

    def __init__(self, message: str, exit_code: int = 1) -> None:
        super().__init__(message)
        self.exit_code = exit_code


class LearnerHungError(LearnerProcessError):
    """The learner process showed no progress within a request's deadline, and was killed. ``hung`` says
    which request and how long it waited, ``stored`` what became of the episodes collected."""

    def __init__(
        self, hung: str, request: str, waited_s: float, stored: str = "every episode collected is stored"
    ) -> None:
        super().__init__(f"{hung}; {stored}: {_RESUME}", exit_code=1)
        self.hung, self.request, self.waited_s = hung, request, waited_s


class _Progress(Protocol):
    """The shared counter the child moves on (a ``RawValue``); only the child writes it."""

    value: int


class _ParentGoneError(Exception):
    """The pipe to the parent closed: the last checkpoint stands."""


def _send(conn: Connection, message: dict[str, Any]) -> None:
    try:
        conn.send_bytes(pack(message))
    except (BrokenPipeError, ConnectionResetError, EOFError):
        raise _ParentGoneError from None


def _reply(conn: Connection, op: str, **fields: Any) -> None:
    _send(conn, {"ok": True, "op": op, **fields})


def _fail(conn: Connection, op: str, exc: BaseException, exit_code: int = 1) -> None:
    _send(conn, {"ok": False, "op": op, "error": f"{type(exc).__name__}: {exc}", "exit_code": exit_code})


def _receive_request(conn: Connection) -> dict[str, Any]:
    try:
        return unpack(conn.recv_bytes())
    except (EOFError, OSError):
        raise _ParentGoneError from None


#: The learner's niceness beside a real-time robot loop on the same computer.
LEARNER_NICE = 10


def robot_runs_in_real_time(robot: RobotConfig) -> bool:
    """A real robot, or an emulator paced by the wall clock: a loop with deadlines (lockstep has none)."""
    return not robot.is_emulated or robot.emulator.clock == "realtime"


def yield_to_the_control_loop() -> None:
    """Lower this process's CPU priority. The control loop beside it has a 5 ms bus cycle and watchdogs of a few
    cycles; a learner that takes a core the loop (or a separate emulator) needs starves them into timeouts, as
    measured with the emulator on 2 cores (can_timeout and imu_timeout in every episode once learning began).
    When the loop waits, the learner still gets the whole CPU: niceness only decides who yields."""
    try:
        os.nice(LEARNER_NICE)
    except OSError:  # not allowed here: the priority stays as it was
        log.warning("could not lower the learner's priority")


def _serve(conn: Connection, progress: _Progress, run_root: str, robot_json: dict[str, Any],
           train_json: dict[str, Any], resume: bool, cfg_hash: str) -> None:  # fmt: skip
    """The child: build the learner, then answer the parent's requests until it says close (or goes away)."""
    # The parent owns Ctrl-C, SIGTERM and SIGHUP: it stops the episode safely, then tells this process to close.
    ignore_stop_signals()
    from minitaur_hil.rl.cpu_tuning import available_cores
    from minitaur_hil.system.learner import Learner

    if train_json.get("torch_threads") is None:
        # The collector (physics) keeps one core busy: the learner takes the rest, at least one.
        train_json = {**train_json, "torch_threads": max(1, available_cores() - 1)}
    robot = RobotConfig.model_validate(robot_json)
    if robot_runs_in_real_time(robot):
        yield_to_the_control_loop()
    try:
        learner = Learner(
            RunDir(Path(run_root)),
            robot,
            TrainConfig.model_validate(train_json),
            resume=resume,
            catch_up=False,  # episodes stored after the checkpoint: ingested after its owed training
        )
    except Exception as exc:  # noqa: BLE001 - every refusal goes back to the parent, which says it
        _fail(conn, "start", exc, exit_code=int(getattr(exc, "exit_code", 2)))
        return
    _reply(conn, "start", counters=learner.counters, owed=learner.updates_owed(),
           stored=learner.stored_not_ingested)  # fmt: skip
    try:
        while _handle(conn, learner, _receive_request(conn), cfg_hash, progress):
            pass
    except _ParentGoneError:
        pass
    finally:
        learner.close()


def _handle(
    conn: Connection, learner: Learner, request: dict[str, Any], cfg_hash: str, progress: _Progress
) -> bool:
    """Answer one request; False after ``close``."""
    op = str(request.get("op"))
    progress.value += 1
    try:
        if op == "store":
            stored = learner.store(str(request["collector"]), int(request["seq"]), request["envelope"])
            _reply(conn, op, stored=stored, counters=learner.counters)
        elif op == "ingest":
            learner.ingest_stored()
            learner.checkpoint({"trainer": "overlapped"})
            _reply(conn, op, counters=learner.counters)
        elif op == "train":
            started = time.monotonic()

            def serve_stores() -> None:  # between two gradient steps: store what the parent collected
                progress.value += 1  # a training that steps is alive, however long it runs
                while conn.poll():
                    during = _receive_request(conn)
                    if during.get("op") == "store":
                        _handle(conn, learner, during, cfg_hash, progress)
                    else:  # anything else would change the replay or the agent under the training
                        _fail(conn, str(during.get("op")), ValueError("only store while training"))

            learner.update(between=serve_stores)
            update_s = time.monotonic() - started
            progress.value += 1
            learner.snapshot_policy_if_due(cfg_hash)
            if learner.counters["updates"]:
                learner.export_weights(cfg_hash)  # policy/latest.npz; the arrays go out on request
            rows = learner.finish_episode_rows(wall_s=float(request.get("wall_s", 0.0)), update_s=update_s)
            # A small reply: it lands in the pipe's buffer even while the parent is busy sending a store, which
            # a reply with the weights (~0.4 MB) would not, and both sides would wait on each other's send.
            _reply(conn, op, rows=rows, counters=learner.counters, update_s=update_s)
        elif op == "weights":
            version, arrays = learner.export_weights(cfg_hash)
            _reply(conn, op, version=version, arrays=arrays, counters=learner.counters)
        elif op == "finish":
            # The run is complete: keep every update made (a stop mid-run keeps the ingest checkpoint).
            learner.checkpoint({"trainer": "overlapped"})
            if learner.counters["updates"]:
                learner.export_weights(cfg_hash)
            _reply(conn, op, counters=learner.counters)
        elif op == "close":
            _reply(conn, op, counters=learner.counters)
            return False
        else:
            _fail(conn, op, ValueError(f"unknown request {op!r}"))
    except _ParentGoneError:
        raise
    except WireError as exc:
        _fail(conn, op, exc, exit_code=2)
    except Exception as exc:
        log.exception("learner process: %s failed", op)
        _fail(conn, op, exc)
    return True


class LearnerProcess:
    """The parent's handle on the learner process. One request at a time, except that ``train`` may be left
    running (:meth:`start_train`) while the parent collects and stores episodes, and collected later
    (:meth:`wait_train`). Every send and every wait has a deadline on the child's progress (the module's
    docstring); a child that misses it is killed and a :class:`LearnerHungError` raised."""

    def __init__(
        self, run_root: Path, robot: RobotConfig, train: TrainConfig, *, resume: bool, cfg_hash: str
    ) -> None:
        context = mp.get_context("spawn")  # no fork of a process that holds pybullet, CAN and mocap sockets
        self._conn, child = context.Pipe()
        self._progress: _Progress = context.RawValue("Q", 0)
        self._run = RunDir(run_root)
        self._timeout_s = float(train.learner_timeout_s)
        self._process = context.Process(
            target=_serve,
            args=(child, self._progress, str(run_root), robot.model_dump(mode="json"),
                  train.model_dump(mode="json"), resume, cfg_hash),
            name="minitaur-learner",
            daemon=True,
        )  # fmt: skip
        self._process.start()
        child.close()
        self._training = False
        self._train_reply: dict[str, Any] | None = None  # arrived while the parent waited for another reply
        self.counters: dict[str, int] = {}
        try:
            first = self._receive("start")
        except BaseException:
            self.close()
            raise
        self.owed_at_start = int(first["owed"])
        self.stored_at_start = int(first["stored"])
        self.weights: tuple[int, dict[str, np.ndarray]] | None = None

    # -- deadlines --------------------------------------------------------------------------------------------
    def _deadline_s(self, op: str) -> float:
        # Building the learner moves no counter: to the parent, importing torch and rebuilding a long run's
        # replay are one step.
        return max(START_TIMEOUT_S, self._timeout_s) if op == "start" else self._timeout_s

    def _watched(self, op: str, label: str, work: Callable[[], T]) -> T:
        """``work()``, a blocking send or receive on the pipe, in a thread of its own: the parent watches the
        child's progress meanwhile, and a child that shows none for ``op``'s deadline is killed (which ends
        ``work`` too) instead of blocking the parent for ever."""
        outcome: list[tuple[bool, Any]] = []

        def run() -> None:
            try:
                outcome.append((True, work()))
            except BaseException as exc:  # noqa: BLE001 - raised again in the parent's thread
                outcome.append((False, exc))

        worker = threading.Thread(target=run, name=f"learner-{op}", daemon=True)
        worker.start()
        limit_s = self._deadline_s(op)
        started = last = time.monotonic()
        seen = self._progress.value
        while True:
            worker.join(_WATCH_S)
            if not worker.is_alive():
                break
            now = time.monotonic()
            if self._progress.value != seen:
                seen, last = self._progress.value, now
            elif now - last >= limit_s:
                raise self._kill_hung(label, now - started, limit_s, worker)
        ok, value = outcome[0]
        if not ok:
            raise value
        return value  # type: ignore[no-any-return]

    def _kill_hung(
        self, label: str, waited_s: float, limit_s: float, worker: threading.Thread
    ) -> LearnerHungError:
        # SIGKILL at once: the child ignores SIGTERM (the parent owns the stop signals), and a hung child has
        # nothing to save: each of its writes is atomic, the last checkpoint and every stored episode stand.
        self._process.kill()
        self._process.join(_REAP_S)
        worker.join(_REAP_S)  # the kill closed the pipe under its send or receive
        self._training, self._train_reply = False, None
        state = (
            "killed" if not self._process.is_alive() else f"sent SIGKILL, yet not gone after {_REAP_S:.0f} s"
        )
        hung = (
            f"the learner process ({self._process.name}, pid {self._process.pid}) hung: no answer to its "
            f"{label} and no progress for {limit_s:.0f} s (waited {waited_s:.0f} s); it was {state}"
        )
        return LearnerHungError(hung, label, waited_s)

    # -- requests ---------------------------------------------------------------------------------------------
    def _gone(self, exc: BaseException) -> LearnerProcessError:
        self._process.join(1.0)  # reaped, so that its exit code is known
        code = self._process.exitcode
        return LearnerProcessError(f"the learner process is gone (exit code {code}): {exc}")

    def _read(self, op: str, label: str) -> dict[str, Any]:
        try:
            reply = unpack(self._watched(op, label, self._conn.recv_bytes))
        except (EOFError, OSError) as exc:
            raise self._gone(exc) from None
        if reply.get("ok") and "counters" in reply:  # replies arrive in the order the child acted
            self.counters = {str(k): int(v) for k, v in reply["counters"].items()}
        return reply

    def _receive(self, op: str, label: str | None = None) -> dict[str, Any]:
        """The reply to ``op``; a training's reply that comes first is kept for :meth:`wait_train`."""
        while True:
            if op == "train" and self._train_reply is not None:
                reply, self._train_reply = self._train_reply, None
            else:
                reply = self._read(op, label or f"{op} request")
                if reply.get("op") == "train" and op != "train":
                    self._train_reply = reply
                    continue
            if reply.get("op") != op:
                raise LearnerProcessError(
                    f"learner process protocol: reply to {reply.get('op')!r}, not {op!r}"
                )
            if not reply.get("ok"):
                raise LearnerProcessError(str(reply.get("error")), int(reply.get("exit_code", 1)))
            return reply

    def _send(self, message: dict[str, Any], label: str | None = None) -> None:
        op = str(message["op"])
        payload = pack(message)
        try:
            self._watched(op, label or f"{op} request", lambda: self._conn.send_bytes(payload))
        except OSError as exc:  # BrokenPipeError: it died (OOM killer, kill -9) since the last reply
            raise self._gone(exc) from None

    def _request(self, op: str, **fields: Any) -> dict[str, Any]:
        if self._training:
            raise LearnerProcessError(f"{op} while training is still running (wait for it first)")
        self._send({"op": op, **fields})
        return self._receive(op)

    def store(self, collector_id: str, seq: int, envelope: dict[str, Any]) -> bool:
        """Store an episode durably (fsynced) before this returns, also while a training runs; False for one
        stored already. When the child dies or hangs meanwhile, the parent stores it before it raises."""
        label = f"store request (episode {seq})"
        try:
            self._send({"op": "store", "collector": collector_id, "seq": seq, "envelope": envelope}, label)
            return bool(self._receive("store", label)["stored"])
        except LearnerHungError as exc:
            if self._process.is_alive():  # not even SIGKILL ends it (stuck in the kernel): it may still write
                unsure = f"episode {seq} may not be stored; its log in {self._run.episodes} has it"
                raise LearnerHungError(exc.hung, exc.request, exc.waited_s, unsure) from None
            raise self._store_here(exc, collector_id, seq, envelope) from None
        except LearnerProcessError as exc:
            if self._process.is_alive():
                raise  # it refused the episode (and said why): nothing was stored
            raise self._store_here(exc, collector_id, seq, envelope) from None

    def _store_here(
        self, exc: LearnerProcessError, collector_id: str, seq: int, envelope: dict[str, Any]
    ) -> LearnerProcessError:
        """The child is gone without having acknowledged the episode, which then exists only here: store it
        (the child's own store is atomic: the episode is there whole, or not at all), and say so."""
        try:
            Inbox(self._run.replay).accept(collector_id, seq, envelope)  # False: the child had stored it
        except (OSError, ValueError) as failed:
            stored = (
                f"episode {seq} could not be stored either ({failed}); its log in {self._run.episodes} has it"
            )
        else:
            stored = f"episode {seq} is stored, and so is every episode collected before it"
        if isinstance(exc, LearnerHungError):
            return LearnerHungError(exc.hung, exc.request, exc.waited_s, stored)
        return LearnerProcessError(f"{exc}; {stored}: continue the run with --resume", exc.exit_code)

    def ingest(self) -> None:
        """Add the stored episodes to the replay and checkpoint (after the training before them ended)."""
        self._request("ingest")

    def start_train(self, wall_s: float = 0.0) -> None:
        """Run the owed updates in the child; the parent goes on meanwhile."""
        if self._training:
            raise LearnerProcessError("training is already running")
        self._send({"op": "train", "wall_s": wall_s})
        self._training = True

    @property
    def training(self) -> bool:
        return self._training

    def wait_train(self) -> list[dict[str, Any]]:
        """The metrics rows of the training started last; the new weights become :attr:`weights`."""
        if not self._training:
            return []
        try:
            reply = self._receive("train")
        except LearnerProcessError:
            self._training = False  # it failed or the child is gone: over either way
            raise
        self._training = False  # only now: interrupted before the reply, close() still collects it
        if self.counters.get("updates", 0):
            self.current_weights()
        rows: list[dict[str, Any]] = list(reply.get("rows", []))
        return rows

    def current_weights(self) -> tuple[int, dict[str, np.ndarray]]:
        """The agent's weights as they are now (resume, or the first trained episode)."""
        reply = self._request("weights")
        arrays = {str(k): np.asarray(v) for k, v in reply["arrays"].items()}
        self.weights = (int(reply["version"]), arrays)
        return self.weights

    def finish(self) -> None:
        """The run reached its steps: checkpoint every update made and write the final policy."""
        self.wait_train()
        self._request("finish")

    def close(self, timeout_s: float = 30.0) -> None:
        """Let a running training end (its rows and policy are written), then stop the child. Idempotent, and
        bounded: a hung child is killed at its deadline."""
        try:
            for step in (self.wait_train, lambda: self._request("close")):
                if not self._process.is_alive():
                    break
                try:
                    step()
                except (LearnerProcessError, OSError) as exc:  # a failed training still lets it close
                    log.warning("learner process: %s", exc)
            self._process.join(timeout_s)
            if self._process.is_alive():
                self._process.kill()  # it ignores SIGTERM
                self._process.join(_REAP_S)
        finally:
            self._conn.close()
