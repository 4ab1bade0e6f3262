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
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import time
from multiprocessing.connection import Connection
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from minitaur_hil.config import RobotConfig
from minitaur_hil.safety.operator import ignore_stop_signals
from minitaur_hil.system.config import TrainConfig
from minitaur_hil.system.wire import WireError, pack, unpack

if TYPE_CHECKING:
    from minitaur_hil.system.learner import Learner

log = logging.getLogger(__name__)

__all__ = ["LearnerProcess", "LearnerProcessError"]

START_TIMEOUT_S = 300.0  # importing torch and replaying a long run's durable replay on resume


class LearnerProcessError(RuntimeError):
    """The learner process refused something or is gone; ``exit_code`` as the CLI should use it."""

    def __init__(self, message: str, exit_code: int = 1) -> None:
        super().__init__(message)
        self.exit_code = exit_code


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


def _serve(conn: Connection, run_root: str, robot_json: dict[str, Any], train_json: dict[str, Any],
           resume: bool, cfg_hash: str) -> None:  # fmt: skip
    """The child: build the learner, then answer the parent's requests until it says close (or goes away)."""
    # The parent owns Ctrl-C, SIGTERM and SIGHUP: it stops the episode safely, then tells this process to close.
    ignore_stop_signals()
    from minitaur_hil.rl.cpu_tuning import available_cores
    from minitaur_hil.system.learner import Learner
    from minitaur_hil.system.rundir import RunDir

    if train_json.get("torch_threads") is None:
        # The collector (physics) keeps one core busy: the learner takes the rest, at least one.
        train_json = {**train_json, "torch_threads": max(1, available_cores() - 1)}
    try:
        learner = Learner(
            RunDir(Path(run_root)),
            RobotConfig.model_validate(robot_json),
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
        while _handle(conn, learner, _receive_request(conn), cfg_hash):
            pass
    except _ParentGoneError:
        pass
    finally:
        learner.close()


def _handle(conn: Connection, learner: Learner, request: dict[str, Any], cfg_hash: str) -> bool:
    """Answer one request; False after ``close``."""
    op = str(request.get("op"))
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
                while conn.poll():
                    during = _receive_request(conn)
                    if during.get("op") == "store":
                        _handle(conn, learner, during, cfg_hash)
                    else:  # anything else would change the replay or the agent under the training
                        _fail(conn, str(during.get("op")), ValueError("only store while training"))

            learner.update(between=serve_stores)
            update_s = time.monotonic() - started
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
    (:meth:`wait_train`)."""

    def __init__(
        self, run_root: Path, robot: RobotConfig, train: TrainConfig, *, resume: bool, cfg_hash: str
    ) -> None:
        context = mp.get_context("spawn")  # no fork of a process that holds pybullet, CAN and mocap sockets
        self._conn, child = context.Pipe()
        self._process = context.Process(
            target=_serve,
            args=(child, str(run_root), robot.model_dump(mode="json"), train.model_dump(mode="json"), resume,
                  cfg_hash),
            name="minitaur-learner",
            daemon=True,
        )  # fmt: skip
        self._process.start()
        child.close()
        self._training = False
        self._train_reply: dict[str, Any] | None = None  # arrived while the parent waited for another reply
        self.counters: dict[str, int] = {}
        try:
            first = self._receive("start", START_TIMEOUT_S)
        except BaseException:
            self.close()
            raise
        self.owed_at_start = int(first["owed"])
        self.stored_at_start = int(first["stored"])
        self.weights: tuple[int, dict[str, np.ndarray]] | None = None

    # -- requests ---------------------------------------------------------------------------------------------
    def _read(self, timeout_s: float | None) -> dict[str, Any]:
        if timeout_s is not None and not self._conn.poll(timeout_s):
            raise LearnerProcessError(f"the learner process did not answer within {timeout_s:.0f} s")
        try:
            reply = unpack(self._conn.recv_bytes())
        except (EOFError, OSError) as exc:
            self._process.join(1.0)  # reaped, so that its exit code is known
            code = self._process.exitcode
            raise LearnerProcessError(f"the learner process is gone (exit code {code}): {exc}") from None
        if reply.get("ok") and "counters" in reply:  # replies arrive in the order the child acted
            self.counters = {str(k): int(v) for k, v in reply["counters"].items()}
        return reply

    def _receive(self, op: str, timeout_s: float | None = None) -> dict[str, Any]:
        """The reply to ``op``; a training's reply that comes first is kept for :meth:`wait_train`."""
        while True:
            if op == "train" and self._train_reply is not None:
                reply, self._train_reply = self._train_reply, None
            else:
                reply = self._read(timeout_s)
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

    def _send(self, message: dict[str, Any]) -> None:
        try:
            self._conn.send_bytes(pack(message))
        except OSError as exc:  # BrokenPipeError: it died (OOM killer, kill -9) since the last reply
            self._process.join(1.0)
            code = self._process.exitcode
            raise LearnerProcessError(f"the learner process is gone (exit code {code}): {exc}") from None

    def _request(self, op: str, **fields: Any) -> dict[str, Any]:
        if self._training:
            raise LearnerProcessError(f"{op} while training is still running (wait for it first)")
        self._send({"op": op, **fields})
        return self._receive(op)

    def store(self, collector_id: str, seq: int, envelope: dict[str, Any]) -> bool:
        """Store an episode durably (fsynced) before this returns, also while a training runs; False for one
        stored already."""
        self._send({"op": "store", "collector": collector_id, "seq": seq, "envelope": envelope})
        return bool(self._receive("store")["stored"])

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
        """Let a running training end (its rows and policy are written), then stop the child. Idempotent."""
        try:
            if self._process.is_alive():
                for step in (self.wait_train, lambda: self._request("close")):
                    try:
                        step()
                    except (LearnerProcessError, OSError) as exc:  # a failed training still lets it close
                        log.warning("learner process: %s", exc)
                self._process.join(timeout_s)
                if self._process.is_alive():
                    self._process.terminate()
                    self._process.join(5.0)
        finally:
            self._conn.close()
