"""``ilqarm serve``: the cell's planning and execution service, driven over Zenoh.

One long-lived process owns the cell: a Zenoh session for the adapters (the executor's
``CellLink``, loopback by default, the same as ``ilqarm execute``) and a separate **service
session** that remote clients reach. Nothing on the service session can reach the adapters
directly: clients only talk to the queryables below, and only the service moves an arm.

Queryables (``<cell>`` = the cell's name), every request a JSON object (plan / run also take
the problem file itself, TOML or JSON), every reply a JSON object ``{"ok": true, "result": ...}``
or ``{"ok": false, "error": {"code", "message", "field"?}}`` (docs/remote.md):

| key | what |
| --- | --- |
| ``ilqarm/<cell>/srv/plan`` | plan a problem (the problem-file schema); reply: the plan, its ``plan_id`` |
| ``ilqarm/<cell>/srv/execute`` | execute a plan (``plan_id`` of an earlier plan, or the plan JSON) |
| ``ilqarm/<cell>/srv/run`` | plan and execute |
| ``ilqarm/<cell>/srv/cancel`` | cancel the running job (a motion: the executor's synchronized stop) |
| ``ilqarm/<cell>/srv/stop`` | cancel, then latch every adapter in STOPPED |
| ``ilqarm/<cell>/srv/status`` | idle / planning / executing / faulted, joint states, last run folder |

State and progress are published on ``ilqarm/<cell>/status``. One job at a time: a plan,
execute or run request while a job runs gets the error ``busy`` at once, never a queue.
Requests are refused before they are parsed when larger than ``MAX_REQUEST_BYTES``; then
they are validated like files (schema, limits, collisions of the start and goal, the plan's
continuous motion against the cell, the Ruckig check and the start state) and a bad request
gets an error reply and no motion. Every request and reply is recorded: in the service's
journal (``<log root>/<UTC time>-serve-<cell>/run.mcap``) and in the MCAP of the job's run
folder while a job runs (``/ilqarm/service/request``, ``/ilqarm/service/reply``).

Requests are parsed and validated by ``requests``; the keys, default configs and port are in
``keys``; the start-up security check is in ``security`` (``require_authenticated_listen``):
the service session listens on 127.0.0.1 only unless its config authenticates every peer
(Zenoh user/password, or TLS with client certificates); an access-control list in the same
config decides which identities may query the motion services and which may only read the
status.
"""

from __future__ import annotations

import collections
import json
import secrets
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from hw_adapters.protocol import AdapterStatus, ControlCode
from planner.plan import Plan

from ..execution.executor import CellLink, Executor, ExecutorConfig
from ..execution.on_cell import execute_recorded, forwarder_priority, record_plan_in_cell
from .keys import PROTOCOL_VERSION, SERVICES, service_key, status_key
from .requests import (
    KEPT_PLANS,
    RequestError,
    parse_execute_request,
    parse_problem_request,
    parse_simple_request,
    problem_in_cell,
    validate_plan_in_cell,
)
from .updates import MAX_UPDATE_BYTES, update_reply

JOB_SERVICES = ("plan", "execute", "run")
MAX_REQUEST_BYTES = {"plan": 1 << 20, "run": 1 << 20, "execute": 8 << 20,
                     "cancel": 4096, "stop": 4096, "status": 4096, "update": MAX_UPDATE_BYTES}
MAX_HANDLERS = 16  # requests being handled at once; more get "overloaded" at once
CANCEL_WAIT_S = 10.0  # a cancel / stop waits this long for the job to end
STATUS_PERIOD_S = (0.5, 0.1)  # status publication period when idle / while a job runs
MONITOR_PERIOD_S = 0.05


# ---------------------------------------------------------------------------------------------
# the service

@dataclass
class ServiceSettings:
    cell: Any  # planner.cell.Cell
    executor: ExecutorConfig = field(default_factory=ExecutorConfig)
    log_root: Path | None = None
    record: bool = True
    rrd: bool = False  # build run.rrd for every job (CPU next to the next motion; ``ilqarm replay`` can)
    max_time_limit: float = 120.0  # s, the most planning time a request may ask for
    max_iterations: int = 1000

    @property
    def cell_name(self) -> str:
        return self.cell.name


@dataclass
class Job:
    """The one running plan / execute / run request."""

    id: str
    kind: str
    request_id: str
    query: Any
    t_recv_ns: int
    state: str = "planning"  # planning | executing
    started_ns: int = field(default_factory=time.monotonic_ns)
    run_dir: Path | None = None
    recorder: Any = None
    plan_id: str = ""
    outcome: str = ""
    cancel_reason: str = ""
    first_command_ns: int = 0
    cancelled: threading.Event = field(default_factory=threading.Event)
    motion_started: threading.Event = field(default_factory=threading.Event)
    done: threading.Event = field(default_factory=threading.Event)
    reply_lock: threading.Lock = field(default_factory=threading.Lock)
    replied: bool = False
    # cancel / stop requests waiting for this job to end: (request id, service, received ns);
    # their replies are recorded in the job's run before its recorder closes
    cancel_requests: list[tuple[str, str, int]] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {"id": self.id, "kind": self.kind, "request_id": self.request_id, "state": self.state,
                "running_s": round((time.monotonic_ns() - self.started_ns) * 1e-9, 3),
                "run_dir": str(self.run_dir) if self.run_dir else None, "plan_id": self.plan_id,
                "cancelled": self.cancelled.is_set()}


class _Cancelled(Exception):
    pass


class _JobObserver:
    """The executor's observer during a job: the run's recorder, progress events, cancel race."""

    def __init__(self, service: Service, job: Job):
        self.service, self.job, self.recorder = service, job, job.recorder

    def on_event(self, event) -> None:
        if self.recorder is not None:
            self.recorder.on_event(event)
        if event.kind == "start":
            self.job.motion_started.set()
            if self.job.cancelled.is_set():  # a cancel that came before execute() cleared its flag
                self.service.executor.cancel(self.job.cancel_reason)
        self.service._events.append({"kind": event.kind, "detail": event.detail, "arm": event.arm,
                                     "job": self.job.id})

    def on_command(self, t_ns, phase, q, qd, qdd) -> None:
        if not self.job.first_command_ns:
            self.job.first_command_ns = t_ns
        if self.recorder is not None:
            self.recorder.on_command(t_ns, phase, q, qd, qdd)

    def on_state(self, report, recv_ns) -> None:
        if self.recorder is not None:
            self.recorder.on_state(report, recv_ns)

    def __getattr__(self, name: str):  # the recorder's optional hooks, when there is a recorder
        if name in ("on_check", "on_spliced_plan") and self.__dict__.get("recorder") is not None:
            return getattr(self.recorder, name)
        raise AttributeError(name)


class Service:
    """The service on two open sessions: ``service_session`` (clients) and ``cell_session``
    (the adapters). ``start()`` declares the queryables; ``close()`` stops any motion."""

    def __init__(self, settings: ServiceSettings, service_session: zenoh.Session,
                 cell_session: zenoh.Session, robot=None):
        from planner.robot import load_arm_model

        self.settings = settings
        self.cell = settings.cell
        self.cell_name = settings.cell_name
        self.robot = robot or load_arm_model()
        self.arm_names = tuple(a.name for a in self.cell.arms)
        self.session, self.cell_session = service_session, cell_session
        self.link = CellLink(cell_session, self.cell_name, self.arm_names)
        self.executor = Executor(self.link, self.robot.limits, settings.executor)
        self._lock = threading.Lock()
        self._job: Job | None = None
        self._plans: collections.OrderedDict[str, Plan] = collections.OrderedDict()
        self._events: collections.deque[dict[str, Any]] = collections.deque(maxlen=256)
        self._handlers = threading.BoundedSemaphore(MAX_HANDLERS)
        self._requests = 0
        self._last_run: str | None = None
        self._last_result: dict[str, Any] | None = None
        self._started = time.monotonic()
        self._closing = threading.Event()
        self._queryables: list = []
        self._status_pub = None
        self._monitor: threading.Thread | None = None
        self._replanner = None  # of the running `run` job: its world updates (remote/updates.py)
        self._solve_worker = None  # the re-solve process, started with the first `run` job
        self.journal = None
        self.writer_pool = None  # writer processes started ahead: a job's recorder opens at once
        if settings.record:
            from ..recording.recorder import RunRecorder
            from ..recording.run_folders import new_run_dir
            from ..recording.writer_process import WriterPool

            self.writer_pool = WriterPool()
            self.journal = RunRecorder(new_run_dir(f"serve-{self.cell_name}", settings.log_root),
                                       f"serve-{self.cell_name}", "serve", rrd=False, writer="process",
                                       pool=self.writer_pool)

    # ---- life cycle
    def start(self) -> None:
        self._status_pub = self.session.declare_publisher(status_key(self.cell_name))
        for name in SERVICES:
            self._queryables.append(self.session.declare_queryable(
                service_key(self.cell_name, name), self._callback(name), complete=True))
        self._monitor = threading.Thread(target=self._monitor_loop, name="ilqarm-service-monitor",
                                         daemon=True)
        self._monitor.start()

    def close(self) -> None:
        """Cancel the running job (a motion ends with the synchronized stop), then undeclare."""
        self._closing.set()
        self._cancel_job("service shutting down")
        for q in self._queryables:
            try:
                q.undeclare()
            except Exception:  # noqa: BLE001 - already closed with the session
                pass
        if self._monitor is not None:
            self._monitor.join(2.0)
        self.link.close()
        if self.journal is not None:
            self.journal.close(outcome="closed")
        if self.writer_pool is not None:
            self.writer_pool.close()  # the spare writer process ends with the service
        if self._solve_worker is not None:
            self._solve_worker.close()

    # ---- status
    def _arm_snapshot(self) -> list[dict[str, Any]]:
        states = self.link.states()
        arms = []
        for name in self.arm_names:
            entry: dict[str, Any] = {"name": name, "alive": bool(self.link.alive.get(name, False))}
            if name in states:
                report, recv_ns = states[name]
                entry.update(q=[float(v) for v in report.q], qd=[float(v) for v in report.qd],
                             status=report.status.name, fault=report.fault.name,
                             message=report.message, age_s=round((time.monotonic_ns() - recv_ns) * 1e-9, 4))
            else:
                entry.update(q=None, qd=None, status="UNKNOWN", fault="NONE", message="no state yet",
                             age_s=None)
            arms.append(entry)
        return arms

    def status(self) -> dict[str, Any]:
        arms = self._arm_snapshot()  # fresh: the latest report of every arm
        with self._lock:
            job, last_run, last_result = self._job, self._last_run, self._last_result
        problems = []
        for a in arms:
            if not a["alive"] or a["q"] is None:
                problems.append(f"{a['name']}: no adapter")
            elif a["status"] == AdapterStatus.FAULT.name:
                problems.append(f"{a['name']}: fault {a['fault']}: {a['message']}")
        state = job.state if job is not None else ("faulted" if problems else "idle")
        return {"version": PROTOCOL_VERSION, "cell": self.cell_name, "state": state,
                "fault": "; ".join(problems), "arms": arms,
                "job": job.to_dict() if job is not None else None,
                "last_run": last_run, "last_result": last_result,
                "plans": list(self._plans), "requests": self._requests,
                "uptime_s": round(time.monotonic() - self._started, 3)}

    def _publish(self, event: dict[str, Any] | None = None) -> None:
        message = self.status()
        if event is not None:
            message["event"] = event
        try:
            self._status_pub.put(json.dumps(message).encode())
        except Exception:  # noqa: BLE001 - session closing
            pass

    def _monitor_loop(self) -> None:
        """Drains the adapters' state reports and publishes the status and progress events."""
        last_publish = 0.0
        while not self._closing.wait(MONITOR_PERIOD_S):
            self.link.states()  # decode what arrived (a running motion's loop does it too)
            busy = self._job is not None
            while self._events:
                self._publish(self._events.popleft())
            now = time.monotonic()
            if now - last_publish >= STATUS_PERIOD_S[busy]:
                last_publish = now
                self._publish()

    def wait_ready(self, timeout: float) -> bool:
        """True once every arm is alive and has reported (for start-up)."""
        return self.link.wait_ready(timeout) is None

    # ---- requests
    def _callback(self, service: str) -> Callable[[zenoh.Query], None]:
        def on_query(query: zenoh.Query) -> None:
            t_recv = time.monotonic_ns()
            with self._lock:
                self._requests += 1
                request_id = f"r{self._requests:06d}"
            payload = query.payload.to_bytes() if query.payload is not None else b""
            self._record_request(request_id, service, str(query.key_expr), payload)
            if not self._handlers.acquire(blocking=False):
                self._reply(query, service, request_id, t_recv, _error(
                    "overloaded", f"{MAX_HANDLERS} requests are being handled; try again"))
                return
            threading.Thread(target=self._handle, name=f"ilqarm-srv-{service}", daemon=True,
                             args=(query, service, request_id, payload, t_recv)).start()
        return on_query

    def _record_request(self, request_id: str, service: str, key_expr: str, payload: bytes) -> None:
        job = self._job
        for rec in (self.journal, job.recorder if job is not None else None):
            if rec is not None:
                rec.record_service_request(request_id, service, key_expr, payload)

    def _reply(self, query, service: str, request_id: str, t_recv: int, reply: dict[str, Any],
               job: Job | None = None) -> None:
        """Send ``reply`` (adding service and request id), record it, finalize the query."""
        reply = {"ok": reply.get("ok", False), "service": service, "request_id": request_id, **reply}
        latency = (time.monotonic_ns() - t_recv) * 1e-9
        current = self._job
        recorders = {id(r): r for r in (self.journal, current.recorder if current is not None else None,
                                        job.recorder if job is not None else None) if r is not None}
        for rec in recorders.values():
            rec.record_service_reply(request_id, service, reply, latency)
        try:
            query.reply(query.key_expr, json.dumps(reply, default=_jsonable).encode())
        except Exception:  # noqa: BLE001 - the querier is gone (timed out); recorded anyway
            pass
        finally:
            query.drop()

    def _handle(self, query, service: str, request_id: str, payload: bytes, t_recv: int) -> None:
        try:
            key = service_key(self.cell_name, service)
            if str(query.key_expr) != key:
                raise RequestError("bad_key", f"query {key} exactly (no wildcards)")
            if str(query.parameters):
                raise RequestError("bad_request", "selector parameters are not accepted")
            if len(payload) > MAX_REQUEST_BYTES[service]:
                raise RequestError("too_large", f"{len(payload)} bytes; {service} accepts at most "
                                                f"{MAX_REQUEST_BYTES[service]}")
            if service in JOB_SERVICES:
                self._start_job(query, service, request_id, payload, t_recv)
                return  # the job replies
            if service == "update":  # waits for the re-solve (this handler thread only)
                self._reply(query, service, request_id, t_recv, update_reply(self._replanner, payload))
                return
            client_id, reason = parse_simple_request(payload)
            if service == "status":
                result = self.status()
            elif service == "cancel":
                result = self._cancel_job(reason or f"cancel request {request_id}",
                                          (request_id, service, t_recv))
            else:
                result = self._stop(reason or f"stop request {request_id}", (request_id, service, t_recv))
            self._reply(query, service, request_id, t_recv, _ok(result, client_id))
        except RequestError as exc:
            self._reply(query, service, request_id, t_recv, {"ok": False, "error": exc.to_dict()})
        except Exception as exc:  # noqa: BLE001 - a bug must not kill the service
            self._reply(query, service, request_id, t_recv,
                        _error("internal", f"{type(exc).__name__}: {exc}"))
        finally:
            self._handlers.release()

    # ---- jobs
    def _start_job(self, query, kind: str, request_id: str, payload: bytes, t_recv: int) -> None:
        with self._lock:
            running = self._job
            if running is None and not self._closing.is_set():
                job = Job(f"j-{secrets.token_hex(4)}", kind, request_id, query, t_recv,
                          state="executing" if kind == "execute" else "planning")
                self._job = job
        if running is not None or self._closing.is_set():
            what = (f"{running.kind} job {running.id} is {running.state}" if running
                    else "the service is closing")
            raise RequestError("busy", f"{what}; one job at a time: wait for it or cancel it")
        self._events.append({"kind": "job", "detail": f"{kind} {job.id} accepted", "job": job.id})
        try:
            if kind == "execute":
                self._job_execute(job, payload)
            else:
                self._job_plan(job, payload, execute=kind == "run")
        except RequestError as exc:
            job.outcome = exc.code
            self._finish_job(job, {"ok": False, "error": exc.to_dict(), "job": job.id})
        except _Cancelled:
            job.outcome = "cancelled"
            self._finish_job(job, {"ok": False, "error": {"code": "cancelled", "message": job.cancel_reason},
                                   "job": job.id})
        except Exception as exc:  # noqa: BLE001
            job.outcome = "internal"
            self._finish_job(job, _error("internal", f"{type(exc).__name__}: {exc}") | {"job": job.id})

    def _open_recorder(self, job: Job, name: str, writer: str) -> None:
        if not self.settings.record:
            return
        from ..recording.recorder import RunRecorder
        from ..recording.run_folders import new_run_dir

        job.run_dir = new_run_dir(name, self.settings.log_root)
        process = writer == "process"
        # the forwarder next to a SCHED_FIFO control loop runs SCHED_FIFO 1, as for `ilqarm run`
        forwarder = forwarder_priority(self.settings.executor) if process else 0
        job.recorder = RunRecorder(job.run_dir, name, f"remote-{job.kind}", rrd=self.settings.rrd,
                                   writer=writer, rt_priority=forwarder,
                                   pool=self.writer_pool if process else None)
        query = job.query
        job.recorder.record_service_request(job.request_id, job.kind, str(query.key_expr),
                                            query.payload.to_bytes() if query.payload is not None else b"")

    def _job_plan(self, job: Job, payload: bytes, execute: bool) -> None:
        from planner.strategy import StrategyOptions
        from planner.strategy import plan as run_planner

        req = parse_problem_request(payload, self.robot, allow_wait=execute)
        problem = req.problem
        problem_in_cell(problem, self.cell)
        if req.from_measured:
            problem = self._from_measured(problem)
        elif execute:
            self._check_start([a.start for a in problem.arms])
        # the planning strategy, like `ilqarm plan` / `run`: max_iterations is the game's first
        # stage budget, time_limit all stages'
        options = StrategyOptions(
            time_limit=min(req.time_limit or self.settings.max_time_limit, self.settings.max_time_limit),
            game_iterations=min(req.max_iterations or StrategyOptions.game_iterations,
                                self.settings.max_iterations))
        self._open_recorder(job, problem.name, "process" if execute else "thread")
        if job.recorder is not None:
            job.recorder.record_problem(problem, options)

        def on_iteration(rec) -> None:
            if job.cancelled.is_set():
                raise _Cancelled()
            if job.recorder is not None:
                job.recorder.on_iteration(rec)
            self._events.append({"kind": "iteration", "detail": f"iteration {rec.iteration}", "job": job.id})

        result = run_planner(problem, options, on_iteration=on_iteration)
        plan_id = f"p-{secrets.token_hex(6)}"
        with self._lock:
            self._plans[plan_id] = result
            while len(self._plans) > KEPT_PLANS:
                self._plans.popitem(last=False)
        job.plan_id = plan_id
        if job.recorder is not None:
            job.recorder.record_plan(result)
            result.save(job.run_dir / "plan.json")
        planned = {"plan_id": plan_id, "success": bool(result.success), "iterations": result.iterations,
                   "planning_time_s": result.planning_time_s, "duration_s": result.duration,
                   "message": result.message, "run_dir": str(job.run_dir) if job.run_dir else None}
        if not execute:
            job.outcome = "solved" if result.success else "not solved"
            self._finish_job(job, _ok(dict(planned, plan=result.to_dict()), req.client_id))
            return
        if not result.success:
            raise RequestError("not_solved", f"not executing an unsolved plan: {result.message}")
        self._motion(job, result, req.wait, req.client_id, extra={"planned": planned}, world=problem)

    def _job_execute(self, job: Job, payload: bytes) -> None:
        req = parse_execute_request(payload, self._plans)
        job.plan_id = req.plan_id
        validation = validate_plan_in_cell(req.plan, self.cell)
        self._open_recorder(job, req.plan.problem or "remote-plan", "process")
        if job.recorder is not None:
            record_plan_in_cell(job.recorder, job.run_dir, self.cell, req.plan)
        self._motion(job, req.plan, req.wait, req.client_id, extra={"validation": validation})

    def _from_measured(self, problem):
        """``problem`` from the arms' measured states (after a stop: plan anew, never resume)."""
        from planner.fields import ProblemError
        from planner.states import with_starts

        states = self.link.states()
        names = [a.name for a in problem.arms]
        missing = [a for a in names if a not in states or not self.link.alive.get(a, False)]
        if missing:
            raise RequestError("rejected", f"no adapter for {', '.join(missing)}")
        moving = [a for a in names if np.max(np.abs(states[a][0].qd)) > 0.01]
        if moving:
            raise RequestError("rejected", f"not at rest: {', '.join(moving)}")
        try:
            return with_starts(problem, [states[a][0].q for a in names])
        except ProblemError as exc:
            raise RequestError("bad_problem", f"measured start: {exc}", exc.field) from None

    def _check_start(self, starts) -> None:
        states = self.link.states()
        missing = [a for a in self.arm_names if a not in states or not self.link.alive.get(a, False)]
        if missing:
            raise RequestError("rejected", f"no adapter for {', '.join(missing)}")
        q = np.array([states[a][0].q for a in self.arm_names])
        err = np.max(np.abs(q - np.asarray(starts, dtype=float)), axis=1)
        tol = self.settings.executor.start_tolerance
        if np.any(err > tol):
            raise RequestError("start_mismatch", "the problem does not start at the measured state: "
                               + ", ".join(f"{a} {e:.4f} rad" for a, e in zip(self.arm_names, err))
                               + f" (tolerance {tol})", "arms")

    def _motion(self, job: Job, plan: Plan, wait: bool, client_id: str, extra: dict[str, Any],
                world=None) -> None:
        """Execute ``plan`` for ``job`` and reply (at the start with ``wait`` false, else at the
        end). ``world``: the problem it was planned for (a `run`): updates re-solve it."""
        if job.cancelled.is_set():
            raise _Cancelled()
        job.state = "executing"
        self._events.append({"kind": "executing", "detail": plan.problem, "job": job.id})
        if not wait:
            threading.Thread(target=self._reply_at_start, args=(job, client_id), daemon=True).start()
        observer = _JobObserver(self, job)
        self.link.observer = self.executor.observer = observer
        if world is not None:
            self._replanner = self._new_replanner(world)
        try:
            result = execute_recorded(self.executor, plan, self.robot.limits, job.recorder, goal=plan.goal)
        finally:
            if self._replanner is not None:
                self._replanner.close()  # its online checks (the worker is the service's)
            self._replanner = None
            self.link.observer = self.executor.observer = None
        cancelled = result.outcome == "aborted" and job.cancelled.is_set()
        job.outcome = "cancelled" if cancelled else result.outcome
        if job.run_dir is not None:
            (job.run_dir / "execution.json").write_text(
                json.dumps(result.to_dict(), indent=1, default=_jsonable))
        body = dict(extra, outcome=job.outcome, reason=result.reason, plan_id=job.plan_id,
                    run_dir=str(job.run_dir) if job.run_dir else None, execution=result.to_dict())
        if result.outcome == "rejected":
            self._finish_job(job, {"ok": False, "error": {"code": "rejected", "message": result.reason},
                                   "result": body})
        else:
            self._finish_job(job, _ok(body, client_id))

    def _new_replanner(self, world):
        from ..execution.replanning import Replanner
        from ..execution.solve_worker import SolveWorker

        if self._solve_worker is None:
            self._solve_worker = SolveWorker()
            threading.Thread(target=self._solve_worker.wait_ready, daemon=True).start()
        replanner = Replanner(self.executor, world, self.robot.limits, self.settings.executor.rate_hz,
                              worker=self._solve_worker)
        replanner.start_online()  # follows moving obstacles between their updates
        return replanner

    def _reply_at_start(self, job: Job, client_id: str) -> None:
        """``wait: false``: reply once streaming began (or the job ended first: its reply)."""
        while not job.motion_started.wait(0.01):
            if job.done.is_set():
                return
        self._job_reply(job, _ok({"accepted": True, "job": job.id, "state": "executing",
                                  "plan_id": job.plan_id,
                                  "run_dir": str(job.run_dir) if job.run_dir else None}, client_id))

    def _job_reply(self, job: Job, reply: dict[str, Any]) -> bool:
        with job.reply_lock:
            if job.replied:
                return False
            job.replied = True
        self._reply(job.query, job.kind, job.request_id, job.t_recv_ns, reply, job=job)
        return True

    def _finish_job(self, job: Job, reply: dict[str, Any]) -> None:
        """Free the job slot (so the client may send the next job as soon as it has the reply),
        reply if not yet done (recorded in the journal and the run), close the run's recorder."""
        with self._lock:
            self._job = None
            self._last_result = {"job": job.id, "kind": job.kind, "outcome": job.outcome,
                                 "run_dir": str(job.run_dir) if job.run_dir else None,
                                 "error": (reply.get("error") or {}).get("code")}
            if job.run_dir is not None:
                self._last_run = str(job.run_dir)
        job.done.set()
        self._events.append({"kind": "finish", "detail": f"{job.kind} {job.id}: {job.outcome}",
                             "job": job.id})
        self._job_reply(job, reply)
        if job.recorder is not None:
            for request_id, service, t_recv in list(job.cancel_requests):
                job.recorder.record_service_reply(
                    request_id, service, {"ok": True, "service": service, "request_id": request_id,
                                          "result": _cancel_result(job, True)},
                    (time.monotonic_ns() - t_recv) * 1e-9)
            job.recorder.close(outcome=job.outcome or None)

    def _cancel_job(self, reason: str, request: tuple[str, str, int] | None = None) -> dict[str, Any]:
        """Cancel the running job and wait (bounded) for it to end. ``request``: the cancel /
        stop request (id, service, received ns), whose reply the job's run records."""
        with self._lock:
            job = self._job
            if job is not None and request is not None:
                job.cancel_requests.append(request)
        if job is None:
            return {"cancelled": False, "detail": "nothing running", "state": self.status()["state"]}
        job.cancel_reason = reason
        job.cancelled.set()
        if job.state == "executing":
            self.executor.cancel(reason)
        return _cancel_result(job, job.done.wait(CANCEL_WAIT_S))

    def _stop(self, reason: str, request: tuple[str, str, int] | None = None) -> dict[str, Any]:
        """Cancel the job, then STOP every adapter (they stay STOPPED until the next motion)."""
        cancelled = self._cancel_job(reason, request)
        with self._lock:
            if self._job is not None:
                raise RequestError("busy", "a new job started while stopping; stop again")
            self.link.control(ControlCode.STOP)
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:
            states = self.link.states()
            if all(a in states and states[a][0].status == AdapterStatus.STOPPED for a in self.arm_names):
                break
            time.sleep(0.02)
        states = self.link.states()
        return dict(cancelled, stopped=True,
                    adapters={a: states[a][0].status.name if a in states else "UNKNOWN"
                              for a in self.arm_names})


def _cancel_result(job: Job, ended: bool) -> dict[str, Any]:
    return {"cancelled": True, "job": job.id, "kind": job.kind, "ended": ended,
            "outcome": job.outcome, "run_dir": str(job.run_dir) if job.run_dir else None}


def _ok(result: dict[str, Any], client_id: str = "") -> dict[str, Any]:
    out = {"ok": True, "result": result}
    if client_id:
        out["id"] = client_id
    return out


def _error(code: str, message: str) -> dict[str, Any]:
    return {"ok": False, "error": {"code": code, "message": message}}


def _jsonable(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"{type(o).__name__} is not JSON serializable")
