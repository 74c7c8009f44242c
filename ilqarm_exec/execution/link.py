"""The executor's end of the wire (``CellLink``: command publishers, state and liveliness
subscribers), and what an execution reports to its observer (``Event``, ``ExecutionObserver``)."""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import zenoh

from hw_adapters import protocol, zenoh_session
from hw_adapters.protocol import ControlCode, ControlRequest, JointStateReport, ProtocolError
from planner.robot import DOF

from .commands import CommandFrames


@dataclass
class Event:
    t_ns: int  # time.monotonic_ns()
    kind: str  # start, abort, fault, lost, cancel, approach, finish, reject, ...
    detail: str = ""
    arm: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {"t_ns": self.t_ns, "kind": self.kind, "detail": self.detail, "arm": self.arm}


class ExecutionObserver(Protocol):
    """What a recorder sees; called from the control loop, so implementations must not block."""

    def on_event(self, event: Event) -> None: ...

    def on_command(self, t_ns: int, phase: str, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> None: ...

    def on_state(self, report: JointStateReport, recv_ns: int) -> None: ...

    # optional: ``on_check(report: CheckReport)`` is called, when present, with every check
    # report the executor acts on (the start check, and the report of a rejected plan);
    # ``on_spliced_plan(plan: Plan)``, with every re-solved plan spliced in (not from the loop)


STATE_QUEUE = 4096  # state reports kept between two drains (the oldest dropped beyond)


class CellLink:
    """The executor's end of the wire (``CellLink``: command publishers, state and liveliness
subscribers), and what an execution reports to its observer (``Event``, ``ExecutionObserver``)."""

    def __init__(self, session, cell: str, arm_names: Sequence[str],
                 observer: ExecutionObserver | None = None):
        self.session, self.cell = session, cell
        self.arm_names = tuple(arm_names)
        self.index = {a: i for i, a in enumerate(self.arm_names)}
        self.observer = observer
        self._lock = threading.Lock()
        self.latest: dict[str, tuple[JointStateReport, int]] = {}
        self.alive: dict[str, bool] = {a: False for a in self.arm_names}
        self.lost_ns: dict[str, int] = {}
        self.received = protocol.ReceiveStats()
        self.latencies_ns: deque[int] = deque(maxlen=200_000)
        self._last_cmd_seq: dict[str, int] = {}
        self.seq = 0
        self.loop_thread: int | None = None  # ident of the thread streaming (it drains the states)
        self.frames = CommandFrames(self.arm_names)
        self.publishers = {a: zenoh_session.declare_command_publisher(session, cell, a)
                           for a in self.arm_names}
        self._puts = [self.publishers[a].put for a in self.arm_names]
        # RESET / HOLD / STOP must never be dropped (a lost HOLD faults the watchdog)
        self.control_publishers = {a: zenoh_session.declare_control_publisher(session, cell, a)
                                   for a in self.arm_names}
        # polled by whoever reads the states (the control loop while streaming): no Python
        # callback thread competes with the loop for the GIL
        self._state_sub = zenoh_session.declare_state_channel(session, cell, None, STATE_QUEUE)
        self._alive_sub = zenoh_session.declare_alive_subscriber(session, cell, self._on_alive)

    def _drain(self) -> None:
        """Decode the state reports received since the last call (on the caller's thread);
        their receipt time is this call's (at most one control period after arrival)."""
        try_recv = self._state_sub.try_recv
        recv_ns = time.monotonic_ns()
        while (sample := try_recv()) is not None:
            if sample.kind == zenoh.SampleKind.DELETE:
                continue
            try:
                report = protocol.decode_as(sample.payload.to_bytes(), JointStateReport)
            except ProtocolError as exc:
                self.received.drop(exc.reason, str(exc))
                continue
            if report.arm not in self.index:
                continue
            self.received.accept()
            self.latest[report.arm] = (report, recv_ns)
            if report.cmd_seq and report.cmd_seq != self._last_cmd_seq.get(report.arm):
                self._last_cmd_seq[report.arm] = report.cmd_seq
                self.latencies_ns.append(report.cmd_recv_ns - report.cmd_stamp_ns)
            if self.observer is not None:
                self.observer.on_state(report, recv_ns)

    def _on_alive(self, arm: str, alive: bool, t_ns: int) -> None:
        if arm not in self.index:
            return
        with self._lock:
            self.alive[arm] = alive
            if not alive:
                self.lost_ns[arm] = t_ns
            else:
                self.lost_ns.pop(arm, None)

    # executor side
    def states(self) -> dict[str, tuple[JointStateReport, int]]:
        """The latest report of every arm (and when it was taken in)."""
        owner = self.loop_thread
        if owner is not None and owner != threading.get_ident():
            # a control loop is streaming and drains every period: another thread (a status
            # query) reads the latest reports without the lock, so it never makes the loop wait
            return dict(self.latest)
        if owner is not None:
            # the loop itself never waits for the lock: a thread that took it just before the
            # loop began may be descheduled inside its drain (the loop would stall behind it,
            # whatever its priority); the reports wait in the channel for the next period
            if self._lock.acquire(blocking=False):
                try:
                    self._drain()
                finally:
                    self._lock.release()
            return dict(self.latest)
        with self._lock:
            self._drain()
            return dict(self.latest)

    def claim(self, thread: int | None) -> None:
        """Make ``thread`` the one that drains the states (None: any caller again). Returns once
        no other thread is inside a drain (one that began before the claim finishes first)."""
        self.loop_thread = thread
        with self._lock:
            pass

    def wait_ready(self, timeout: float) -> str | None:
        """None when every arm is alive and has reported a state; else what is missing."""
        deadline = time.monotonic() + timeout
        while True:
            states = self.states()
            with self._lock:
                missing = [a for a in self.arm_names if not self.alive[a] or a not in states]
            if not missing:
                return None
            if time.monotonic() > deadline:
                return (f"no adapter for {', '.join(missing)} (no liveliness token or state within "
                        f"{timeout:g} s)")
            time.sleep(0.01)

    def measured(self) -> tuple[np.ndarray, np.ndarray]:
        states = self.states()
        q = np.array([states[a][0].q for a in self.arm_names])
        qd = np.array([states[a][0].qd for a in self.arm_names])
        return q, qd

    def send(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> int:
        """Publish every arm's command for the same instant; returns the stamp (monotonic ns)."""
        row = np.empty((len(self.arm_names), 3, DOF), dtype="<f8")
        row[:, 0], row[:, 1], row[:, 2] = q, qd, qdd
        if not np.all(np.isfinite(row)):
            raise ValueError("command contains NaN or infinite values")
        data = memoryview(row).cast("B")
        n = CommandFrames.VALUES_BYTES
        return self.send_values([data[a * n:(a + 1) * n] for a in range(len(self.arm_names))])

    def send_values(self, values: Sequence) -> int:
        """Publish one 144-byte q, qd, qdd block per arm (e.g. ``CommandTable.values(i)``) for
        the same instant; returns the stamp (monotonic ns)."""
        self.seq += 1
        seq, frame = self.seq, self.frames.frame
        stamp = time.monotonic_ns()  # taken just before the puts: the latency starts here
        for a, put in enumerate(self._puts):
            put(frame(a, seq, stamp, values[a]))
        return stamp

    def control(self, code: ControlCode, arms: Sequence[str] | None = None) -> None:
        self.seq += 1
        stamp = time.monotonic_ns()
        for arm in arms or self.arm_names:
            self.control_publishers[arm].put(ControlRequest(arm, self.seq, stamp, code).encode())

    def latency_percentiles_ms(self) -> tuple[float, float]:
        with self._lock:
            lat = np.array(self.latencies_ns, dtype=float)
        if lat.size == 0:
            return float("nan"), float("nan")
        return float(np.percentile(lat, 50)) / 1e6, float(np.percentile(lat, 99)) / 1e6

    def close(self) -> None:
        for sub in (self._state_sub, self._alive_sub):
            try:
                sub.undeclare()
            except Exception:  # already closed with the session
                pass
        for pub in [*self.publishers.values(), *self.control_publishers.values()]:
            try:
                pub.undeclare()
            except Exception:
                pass
