"""The writer: builds, encodes and writes a run's messages into its MCAP (``WriterCore``), on
the recorder's writer thread or in a writer process (``writer_process``)."""

from __future__ import annotations

import collections
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from . import ros2_msgs as M
from .messages import RESULT_SUMMARY_KEYS, json_default, plan_message
from .scene import UR_JOINTS, LinkFrames, Scene
from .summary import TrackingStats


class WriterCore:
    """Everything the writer does: builds, encodes and writes the messages, keeps statistics.

    Runs on the recorder's writer thread, or in a writer process (``WriterProcess``) for
    executions. Items are tuples ``(kind, ...)``, see
    ``RunRecorder``'s producers."""

    def __init__(self, mcap_path: str, *, wall_offset: int, chunk_size: int = 256 * 1024,
                 flush_interval: float = 0.2, tf_period_ns: int = 20_000_000, fast_cdr: bool = True):
        from mcap.writer import CompressionType
        from mcap_ros2.writer import Writer

        self.mcap_path = Path(mcap_path)
        self.flush_interval = float(flush_interval)
        self.tf_period_ns = int(tf_period_ns)
        self._wall_offset = int(wall_offset)
        self._file = open(self.mcap_path, "wb")
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._schemas = {name: self._writer.register_msgdef(name, text)
                         for name, text in M.SCHEMAS.items()}
        self._mcap = self._writer._writer  # the mcap.writer.Writer behind mcap_ros2's
        self._channels: dict[str, int] = {}
        self._fast = M.FastEncoders(UR_JOINTS) if fast_cdr else None
        self.counts: dict[str, int] = collections.Counter()
        self.flushes = 0
        self.errors: list[str] = []
        self._frames: LinkFrames | None = None
        self._scene: Scene | None = None
        self._exec_origin_ns: int | None = None
        self._exec_end_ns: int | None = None
        self._exec_bytes0 = self._exec_bytes1 = 0
        self._latest_meas: dict[str, tuple[Any, int]] = {}
        self._last_status: dict[str, Any] = {}
        self._last_safety: dict[str, tuple[str, str, str, str]] = {}
        self._last_tf_ns = -(1 << 62)
        self._exec_arms: tuple[str, ...] = ()
        self.tracking: TrackingStats | None = None
        self.events: list[dict[str, Any]] = []
        self.plan_info: dict[str, Any] = {}
        self.result_info: dict[str, Any] = {}
        self.checks: list[dict[str, Any]] = []
        self.service: dict[str, dict[str, int]] = {"requests": {}, "errors": {}}
        self.iterations = self.commands = self.states = 0
        # the longest pauses between consecutive commands and between one arm's state reports:
        # which side stalled when an adapter's watchdog fires
        self._last_cmd_ns: int | None = None
        self.max_cmd_gap_ns = 0
        self._last_state_ns: dict[str, int] = {}
        self.max_state_gap_ns: dict[str, int] = {}
        self._last_flush = time.monotonic()
        self._dirty = False
        self.finished = False

    # ---- the loop's helpers
    def handle_safe(self, item: tuple) -> None:
        try:
            self.handle(item)
        except Exception as exc:  # noqa: BLE001 - a bad item must not stop recording
            if len(self.errors) < 20:
                self.errors.append(f"{item[0]}: {type(exc).__name__}: {exc}")
        self._dirty = True

    def flush_due(self) -> float:
        """Seconds until the next periodic flush (<= 0: now)."""
        return self.flush_interval - (time.monotonic() - self._last_flush)

    def maybe_flush(self) -> None:
        now = time.monotonic()
        if self._dirty and now - self._last_flush >= self.flush_interval:
            self.flush()
            self._last_flush, self._dirty = now, False

    def flush(self) -> None:
        self._mcap.flush()  # ends the open chunk, writes it and flushes the file
        self.flushes += 1

    def finish(self) -> dict[str, Any]:
        """Finish the MCAP (summary section) and return the statistics."""
        if not self.finished:
            self.finished = True
            try:
                self._writer.finish()
            finally:
                self._file.close()
        exec_s = None
        if self._exec_origin_ns is not None and self._exec_end_ns is not None:
            exec_s = (self._exec_end_ns - self._exec_origin_ns) * 1e-9
        exec_bytes = max(0, self._exec_bytes1 - self._exec_bytes0)
        return {"counts": dict(sorted(self.counts.items())), "flushes": self.flushes,
                "errors": self.errors, "events": self.events, "plan_info": self.plan_info,
                "result_info": self.result_info, "checks": self.checks, "service": self.service,
                "tracking": self.tracking.to_dict() if self.tracking is not None else None,
                "iterations": self.iterations, "commands": self.commands, "states": self.states,
                "execution_s": exec_s, "execution_bytes": exec_bytes,
                "max_command_gap_ms": self.max_cmd_gap_ns / 1e6,
                "max_state_gap_ms": {a: g / 1e6 for a, g in sorted(self.max_state_gap_ns.items())}}

    # ---- writing
    def _channel(self, topic: str, schema: str) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            cid = self._mcap.register_channel(topic, "cdr", self._schemas[schema].id)
            self._channels[topic] = cid
        return cid

    def _write_bytes(self, topic: str, schema: str, data: bytes, mono_ns: int, seq: int = 0) -> None:
        log_ns = mono_ns + self._wall_offset
        self._mcap.add_message(self._channel(topic, schema), log_ns, data, log_ns, seq)
        self.counts[topic] += 1

    def _write(self, topic: str, schema: str, msg: dict, mono_ns: int, seq: int = 0) -> None:
        """CDR-encode ``msg`` with mcap_ros2's encoder for ``schema`` and write it."""
        self._write_bytes(topic, schema, lib_encoder(schema)(msg), mono_ns, seq)

    def _joint_state(self, topic: str, t_ns: int, q, qd, mono_ns: int, seq: int) -> None:
        if self._fast is not None:
            data = self._fast.joint_state(t_ns, list(q), list(qd))
            self._write_bytes(topic, "sensor_msgs/msg/JointState", data, mono_ns, seq)
        else:
            self._write(topic, "sensor_msgs/msg/JointState",
                        M.joint_state({"stamp": M.stamp_ns(t_ns), "frame_id": ""}, UR_JOINTS, q, qd),
                        mono_ns, seq)

    def _tf(self, topic: str, t_ns: int, kind: str, poses: np.ndarray, mono_ns: int, seq: int = 0) -> None:
        """TFMessage world -> every link of every arm; poses (N, L, 4, 4)."""
        prefix = M.TF_FRAME_PREFIX[kind]
        children = [f"{prefix}{arm}/{link}" for arm in self._scene.arm_names for link in self._frames.links]
        flat_poses = poses.reshape(-1, 4, 4)
        if self._fast is not None:
            data = self._fast.tf(t_ns, M.WORLD_FRAME, children, flat_poses)
            self._write_bytes(topic, "tf2_msgs/msg/TFMessage", data, mono_ns, seq)
        else:
            hdr = {"stamp": M.stamp_ns(t_ns), "frame_id": M.WORLD_FRAME}
            self._write(topic, "tf2_msgs/msg/TFMessage",
                        M.tf_message(hdr, list(zip(children, flat_poses))), mono_ns, seq)

    def _exec_ns(self, mono_ns: int) -> int:
        origin = self._exec_origin_ns if self._exec_origin_ns is not None else mono_ns
        return mono_ns - origin

    def _exec_t(self, mono_ns: int) -> float:
        """Seconds since the execution began (0 before any did)."""
        return self._exec_ns(mono_ns) * 1e-9

    # ---- items
    def handle(self, item: tuple) -> None:
        kind = item[0]
        if kind == "cmd":
            self._handle_command(*item[1:])
        elif kind == "state":
            self._handle_state(*item[1:])
        elif kind == "event":
            self._handle_event(*item[1:])
        elif kind == "clock":
            _, t, plan_time, rate, target, scalings = item
            self._write(M.TOPIC_CLOCK, "ilqarm_msgs/msg/ExecutionClock", {
                "header": M.header(self._exec_t(t)), "plan_time": plan_time, "rate": rate,
                "target": target, "arm_names": list(self._exec_arms),
                "speed_scaling": list(scalings)}, t)
        elif kind == "iter":
            self._handle_iteration(*item[1:])
        elif kind == "scene":
            self._scene = item[1]
            try:
                self._frames = LinkFrames(item[1])
            except Exception as exc:  # noqa: BLE001 - no TF topics then
                self._frames = None
                self.errors.append(f"scene: {type(exc).__name__}: {exc}")
        elif kind == "problem":
            _, t, msg = item
            self._write(M.TOPIC_PROBLEM, "ilqarm_msgs/msg/Problem", msg, t)
        elif kind == "plan":
            self._handle_plan(*item[1:])
        elif kind == "spliced":
            _, t, plan = item
            msg = dict(plan_message(plan), header=M.header(self._exec_t(t)))
            self._write(M.TOPIC_SPLICED, "ilqarm_msgs/msg/Plan", msg, t)
        elif kind == "check":
            _, t, msg = item
            msg = dict(msg, header=M.header(self._exec_t(t)))
            self._write(M.TOPIC_CHECK, "ilqarm_msgs/msg/CheckReport", msg, t)
            self.checks.append({"kind": msg["kind"], "ok": bool(msg["ok"]),
                                "violations": len(msg["violations"]), "summary": msg["summary"]})
        elif kind in ("srv_request", "srv_reply"):
            _, t, msg = item
            msg = dict(msg, header=M.header(self._exec_t(t)))
            if kind == "srv_request":
                self._write(M.TOPIC_SERVICE_REQUEST, "ilqarm_msgs/msg/ServiceRequest", msg, t)
                counts = self.service["requests"]
                counts[msg["service"]] = counts.get(msg["service"], 0) + 1
            else:
                self._write(M.TOPIC_SERVICE_REPLY, "ilqarm_msgs/msg/ServiceReply", msg, t)
                if msg["error_code"]:
                    errors = self.service["errors"]
                    errors[msg["error_code"]] = errors.get(msg["error_code"], 0) + 1
        elif kind == "exec_begin":
            _, t, arms = item
            self._exec_origin_ns = t
            self._exec_arms = tuple(arms)
            self.tracking = TrackingStats(arms)
            self.flush()
            self._exec_bytes0 = self._file.tell()
        elif kind == "exec_end":
            _, t, result = item
            self._exec_end_ns = t
            self._handle_result(t, result)
            self.flush()
            self._exec_bytes1 = self._file.tell()

    def _handle_iteration(self, t: int, rec) -> None:
        q = np.asarray(rec.q, float)
        names = list(self._scene.arm_names) if self._scene else [f"arm{i}" for i in range(q.shape[1])]
        costs = [float(c) for c in np.asarray(rec.costs).ravel()]
        self._write(M.TOPIC_ITERATION, "ilqarm_msgs/msg/SolverIteration", {
            "header": M.header(rec.elapsed_s), "iteration": int(rec.iteration), "arm_names": names,
            "costs": costs, "total_cost": float(sum(costs)), "step_size": float(rec.step_size),
            "convergence": float(rec.convergence), "min_distance": float(rec.min_distance),
            "collision_scale": float(rec.collision_scale), "elapsed_s": float(rec.elapsed_s),
            "knots": q.shape[0], "arms": q.shape[1], "dof": q.shape[2], "q": M.flat(q),
            "qd": M.flat(rec.qd)}, t, seq=int(rec.iteration))
        self.iterations += 1

    def _handle_plan(self, t: int, plan) -> None:
        self._write(M.TOPIC_PLAN, "ilqarm_msgs/msg/Plan", plan_message(plan), t)
        q, qd = np.asarray(plan.q, float), np.asarray(plan.qd, float)
        for a, arm in enumerate(plan.arm_names):
            topic = M.joint_state_topic(arm, "planned")
            for k in range(q.shape[0]):
                self._joint_state(topic, int(round(k * plan.dt * 1e9)), q[k, a], qd[k, a], t, k)
        if self._frames is not None and tuple(self._scene.arm_names) == tuple(plan.arm_names):
            poses = self._frames.poses(q)  # (K, N, L, 4, 4)
            for k in range(q.shape[0]):
                self._tf(M.TOPIC_TF_PLANNED, int(round(k * plan.dt * 1e9)), "planned", poses[k], t, k)
        self.plan_info = {"problem": plan.problem, "success": bool(plan.success),
                          "iterations": int(plan.iterations),
                          "planning_time_s": float(plan.planning_time_s),
                          "duration_s": float(plan.duration), "knots": int(q.shape[0]),
                          "path_length": plan.path_length(), "message": plan.message,
                          "route": plan.route, "arm_names": list(plan.arm_names)}

    def _handle_command(self, t: int, phase: str, q, qd) -> None:
        names = self._exec_arms
        if not names:
            return
        if isinstance(q, bytes):
            q = np.frombuffer(q).reshape(len(names), -1)
            qd = np.frombuffer(qd).reshape(len(names), -1)
        self.commands += 1
        seq = self.commands
        if self._last_cmd_ns is not None:
            self.max_cmd_gap_ns = max(self.max_cmd_gap_ns, t - self._last_cmd_ns)
        self._last_cmd_ns = t
        t_exec = self._exec_ns(t)
        for a, arm in enumerate(names):
            self._joint_state(M.joint_state_topic(arm, "commanded"), t_exec, q[a], qd[a], t, seq)
        latest = self._latest_meas
        meas = None
        if len(latest) == len(names):
            meas = np.array([latest[arm][0].q for arm in names])
            err = q - meas
            max_abs = np.max(np.abs(err), axis=1)
            age = [(t - latest[arm][1]) * 1e-9 for arm in names]
            dof = q.shape[1]
            if self._fast is not None:
                data = self._fast.tracking_error(t_exec, phase, names, dof, err.ravel().tolist(),
                                                 max_abs.tolist(), age)
                self._write_bytes(M.TOPIC_TRACKING, "ilqarm_msgs/msg/TrackingError", data, t, seq)
            else:
                self._write(M.TOPIC_TRACKING, "ilqarm_msgs/msg/TrackingError", {
                    "header": {"stamp": M.stamp_ns(t_exec), "frame_id": ""}, "phase": phase,
                    "arm_names": list(names), "dof": dof, "error": M.flat(err),
                    "max_abs": M.flat(max_abs), "state_age": age}, t, seq)
            if self.tracking is not None:
                self.tracking.add(phase, max_abs)
        if (self._frames is not None and self.tf_period_ns
                and tuple(self._scene.arm_names) == names
                and t - self._last_tf_ns >= self.tf_period_ns * 0.95):
            self._last_tf_ns = t
            both = self._frames.poses(np.stack([q, meas]) if meas is not None else q[None])
            self._tf(M.TOPIC_TF_COMMANDED, t_exec, "commanded", both[0], t, seq)
            if meas is not None:
                self._tf(M.TOPIC_TF_MEASURED, t_exec, "measured", both[1], t, seq)

    def _handle_state(self, recv_ns: int, report) -> None:
        arm = report.arm
        if self._exec_arms and arm not in self._exec_arms:
            return
        self.states += 1
        last = self._last_state_ns.get(arm)
        if last is not None:
            self.max_state_gap_ns[arm] = max(self.max_state_gap_ns.get(arm, 0), recv_ns - last)
        self._last_state_ns[arm] = recv_ns
        self._latest_meas[arm] = (report, recv_ns)
        self._joint_state(M.joint_state_topic(arm, "measured"), self._exec_ns(recv_ns), report.q,
                          report.qd, recv_ns, int(report.seq) & 0xFFFFFFFF)
        status = getattr(report.status, "name", str(report.status))
        safety = (status, getattr(report.fault, "name", str(report.fault)),
                  getattr(report, "safety_mode", "") or "", getattr(report, "runtime_state", "") or "")
        before = self._last_safety.get(arm)
        if safety != before:  # the arm's safety state, whenever it changes
            self._last_safety[arm] = safety
            self._write(M.TOPIC_SAFETY, "ilqarm_msgs/msg/ArmSafety", {
                "header": M.header(self._exec_t(recv_ns)), "arm": arm, "status": safety[0],
                "fault": safety[1], "safety_mode": safety[2], "runtime_state": safety[3],
                "speed_scaling": float(getattr(report, "speed_scaling", 1.0)),
                "message": report.message}, recv_ns)
            if before is not None and safety[2:] != before[2:]:
                self._handle_event(recv_ns, "safety", f"{arm} safety mode {safety[2] or '?'}, "
                                   f"program {safety[3] or '?'}", arm)
        previous = self._last_status.get(arm)
        self._last_status[arm] = status
        if status == "FAULT" and previous != "FAULT":
            fault = getattr(report.fault, "name", str(report.fault))
            self._handle_event(recv_ns, "fault", f"{arm} fault {fault}: {report.message}", arm,
                               cause=f"{fault}: {report.message}")

    def _handle_event(self, t: int, kind: str, detail: str, arm: str, cause: str | None = None) -> None:
        outcome = ""
        if cause is None:
            cause = detail if kind in ("abort", "cancel", "reject") else ""
        if kind == "finish":
            outcome = detail.split(":", 1)[0]
        self._write(M.TOPIC_EVENTS, "ilqarm_msgs/msg/ExecutionEvent", {
            "header": M.header(self._exec_t(t)), "kind": kind, "detail": detail, "arm": arm,
            "cause": cause, "outcome": outcome}, t)
        self.events.append({"t_s": round(self._exec_t(t), 6), "kind": kind, "detail": detail,
                            "arm": arm, "log_time_ns": t + self._wall_offset})

    def _handle_result(self, t: int, d: dict) -> None:
        def num(key, default=math.nan):
            v = d.get(key)
            return float(v) if v is not None else default

        self._write(M.TOPIC_RESULT, "ilqarm_msgs/msg/ExecutionResult", {
            "header": M.header(self._exec_t(t)), "outcome": d["outcome"], "reason": d["reason"],
            "arm_names": list(d["arm_names"]), "duration_s": num("duration_s"),
            "ticks": int(d["ticks"]), "deadline_misses": int(d["deadline_misses"]),
            "lateness_p50_ms": num("lateness_p50_ms"), "lateness_p99_ms": num("lateness_p99_ms"),
            "latency_p50_ms": num("latency_p50_ms"), "latency_p99_ms": num("latency_p99_ms"),
            "max_tracking_error": M.flat(d["max_tracking_error"]),
            "final_error": M.flat(d["final_error"]), "retime_factor": num("retime_factor", 1.0),
            "result_json": json.dumps(d, default=json_default)}, t)
        self.result_info = {k: d.get(k) for k in RESULT_SUMMARY_KEYS}


_LIB_ENCODERS: dict[str, Any] = {}


def lib_encoder(schema: str):
    """mcap_ros2's CDR encoder for one of ``M.SCHEMAS`` (what its Writer uses), built once."""
    enc = _LIB_ENCODERS.get(schema)
    if enc is None:
        from mcap_ros2._dynamic import serialize_dynamic

        enc = _LIB_ENCODERS[schema] = serialize_dynamic(schema, M.SCHEMAS[schema])[schema]
    return enc


def warm_up() -> None:
    """What every run's writer needs, loaded while it is idle: the MCAP / ros2 writer modules
    and the CDR encoders of every schema (``WriterCore._write`` takes them from the cache)."""
    import mcap.writer  # noqa: F401
    import mcap_ros2.writer  # noqa: F401

    for name in M.SCHEMAS:
        lib_encoder(name)


