"""ROS 2 message definitions (``ros2msg`` text) of everything a run records, and builders.

Standard messages (``sensor_msgs/msg/JointState``, ``tf2_msgs/msg/TFMessage``) are spelled as
``ros2 bag`` writes them (the top-level definition, then every dependency after a line of
``=`` and a ``MSG: pkg/Type`` line), so Foxglove, Rerun's MCAP importer and ``ros2 bag`` decode
them. The project's own messages live in the ``ilqarm_msgs`` package (there is no ROS package
to install: the full definition travels in the MCAP schema record, which is all a CDR decoder
needs). Arrays of matrices are flat ``float64[]`` in row-major order with their shape in
``uint32`` fields next to them.

Messages are CDR-encoded by ``mcap_ros2``'s encoder for their schema, except the high-rate
ones (joint states, link frames, tracking errors), which ``FastEncoders`` packs into the same
bytes (a test compares them with ``mcap_ros2``'s) about ten times faster.
``builtin_interfaces/Time`` stamps carry the plan or execution time (seconds since the plan /
execution started), never wall-clock time, which is the MCAP log time.
"""

from __future__ import annotations

import math
import struct as _struct
from collections.abc import Sequence
from typing import Any

import numpy as np

SEP = "=" * 80

_TIME = """int32 sec
uint32 nanosec"""

_HEADER = """builtin_interfaces/Time stamp
string frame_id"""


def _with_deps(main: str, deps: Sequence[tuple[str, str]]) -> str:
    parts = [main.strip()]
    for name, text in deps:
        parts.append(f"{SEP}\nMSG: {name}\n{text.strip()}")
    return "\n".join(parts) + "\n"


_STD_DEPS = [("std_msgs/Header", _HEADER), ("builtin_interfaces/Time", _TIME)]

JOINT_STATE = _with_deps("""
std_msgs/Header header
string[] name
float64[] position
float64[] velocity
float64[] effort
""", _STD_DEPS)

TF_MESSAGE = _with_deps("""
geometry_msgs/TransformStamped[] transforms
""", [("geometry_msgs/TransformStamped", """
std_msgs/Header header
string child_frame_id
geometry_msgs/Transform transform
"""), ("geometry_msgs/Transform", """
geometry_msgs/Vector3 translation
geometry_msgs/Quaternion rotation
"""), ("geometry_msgs/Vector3", """
float64 x
float64 y
float64 z
"""), ("geometry_msgs/Quaternion", """
float64 x
float64 y
float64 z
float64 w
""")] + _STD_DEPS)

_OBSTACLE = """
# A static obstacle in world coordinates (m): box (center, size = full extents), sphere
# (center, radius), cylinder (center, radius, length along world z).
string type
float64[3] center
float64[3] size
float64 radius
float64 length
"""

PROBLEM = _with_deps("""
# The planning problem (or, for `ilqarm execute`, the cell the plan runs in).
std_msgs/Header header
string name
string source            # "problem" (a problem file) or "cell" (a cell file and the plan)
float64 dt               # s
float64 horizon          # s
string[] arm_names
float64[] bases          # arms x 4: x, y, z (m), yaw (rad) of each arm's UR base in the world
float64[] start          # arms x 6 (rad, UR joint order)
float64[] goal           # arms x 6
ilqarm_msgs/Obstacle[] obstacles
string problem_toml      # the problem in the file format (round-trips through ilqarm plan)
string options_json      # planner options (JSON), empty when not planned here
string urdf_path         # robot model the arms use
""", [("ilqarm_msgs/Obstacle", _OBSTACLE)] + _STD_DEPS)

SOLVER_ITERATION = _with_deps("""
# One iteration of the ILQ game solver. header.stamp: time since planning started.
std_msgs/Header header
uint32 iteration         # 1-based, counted over every initialization of one solve
string[] arm_names
float64[] costs          # every player's cost after the step
float64 total_cost
float64 step_size        # line-search eta accepted (0: no step lowered the cost)
float64 convergence      # largest joint change of the full LQ step (rad)
float64 min_distance     # m, over all capsule pairs at the knots
float64 collision_scale
float64 elapsed_s
uint32 knots             # T + 1
uint32 arms
uint32 dof
float64[] q              # knots x arms x dof (rad), the iterate
float64[] qd             # knots x arms x dof (rad/s)
""", _STD_DEPS)

PLAN = _with_deps("""
# The planner's output. header.stamp: planning time.
std_msgs/Header header
string problem
string[] arm_names
float64 dt
uint32 knots
uint32 arms
uint32 dof
float64[] q              # knots x arms x dof
float64[] qd             # knots x arms x dof
float64[] qdd            # (knots - 1) x arms x dof, constant between knots
float64[] goal           # arms x dof (empty when unknown)
bool success
bool converged
uint32 iterations
float64 planning_time_s
string route
string message
float64[] costs
float64 path_length
string validation_json
""", _STD_DEPS)

CHECK_REPORT = _with_deps("""
# A Ruckig plan check or a start check (ilqarm_exec.check.CheckReport).
std_msgs/Header header
string kind              # "plan" or "start"
bool ok
string[] arm_names
float64 dt
uint32 segments
float64 check_time_s
string[] ratio_arms
float64[] max_duration_ratio
bool truncated
ilqarm_msgs/Violation[] violations
string summary
""", [("ilqarm_msgs/Violation", """
string arm
string joint
float64 time
string limit
float64 value            # NaN: unknown
float64 bound
string where
string detail
""")] + _STD_DEPS)

EXECUTION_EVENT = _with_deps("""
# start, approach, abort, cancel, reject, fault, scaling, pause, resume, safety, finish
# (ilqarm_exec.execution.link.Event).
std_msgs/Header header   # stamp: execution time
string kind
string detail
string arm
string cause             # abort / cancel / reject / fault: why
string outcome           # finish: succeeded | aborted
""", _STD_DEPS)

TRACKING_ERROR = _with_deps("""
# Commanded minus measured joint positions at one control tick.
std_msgs/Header header   # stamp: execution time of the command
string phase             # plan, approach, settle, stopping
string[] arm_names
uint32 dof
float64[] error          # arms x dof (rad), commanded - latest measured
float64[] max_abs        # per arm (rad)
float64[] state_age      # per arm (s): command time minus the measured state's receive time
""", _STD_DEPS)

EXECUTION_CLOCK = _with_deps("""
# The shared plan clock (ilqarm_exec.execution.clock): how far the plan has got and how fast it
# runs. Every tick while the clock is scaled, every 10th tick at full speed.
std_msgs/Header header   # stamp: execution time
float64 plan_time        # s of plan (and final approach) commanded so far
float64 rate             # plan seconds per second: 1 full speed, 0 every arm holding
float64 target           # what the rate follows: the slowest arm's speed scaling
string[] arm_names
float64[] speed_scaling  # per arm, as its adapter reports it (clipped to [0, 1])
""", _STD_DEPS)

ARM_SAFETY = _with_deps("""
# An arm's safety state as its adapter reports it, recorded when it changes.
std_msgs/Header header   # stamp: execution time
string arm
string status            # OK, IDLE, STOPPING, STOPPED, FAULT
string fault             # NONE, PROTECTIVE_STOP, EMERGENCY_STOP, SAFETY, ROBOT_MODE, ...
string safety_mode       # UR safety mode (NORMAL, REDUCED, PROTECTIVE_STOP, ...), "" if not reported
string runtime_state     # UR program state (PLAYING, PAUSED, ...), "" if not reported
float64 speed_scaling
string message
""", _STD_DEPS)

EXECUTION_RESULT = _with_deps("""
# The executor's result (ilqarm_exec.executor.ExecutionResult).
std_msgs/Header header
string outcome           # succeeded | aborted | rejected
string reason
string[] arm_names
float64 duration_s
uint32 ticks
uint32 deadline_misses
float64 lateness_p50_ms
float64 lateness_p99_ms
float64 latency_p50_ms
float64 latency_p99_ms
float64[] max_tracking_error
float64[] final_error
float64 retime_factor
string result_json
""", _STD_DEPS)

SERVICE_REQUEST = _with_deps("""
# A request to the remote-control service (ilqarm serve), as it arrived (ilqarm_exec.service).
std_msgs/Header header   # stamp: execution time during an execution, else 0
string request_id        # the service's id of this request (replies carry the same)
string service           # plan, execute, run, cancel, stop, status
string key_expr          # the query's key expression
uint32 size              # payload bytes
string body              # the payload as UTF-8 (invalid bytes escaped), cut at 64 KiB
bool truncated           # body was cut
""", _STD_DEPS)

SERVICE_REPLY = _with_deps("""
# The service's reply to one request (ilqarm_exec.service).
std_msgs/Header header   # stamp: execution time during an execution, else 0
string request_id
string service
bool ok
string error_code        # empty when ok; busy, bad_request, too_large, bad_problem, ...
string error_message
float64 latency_s        # request received -> reply sent
string reply_json        # the reply, cut at 64 KiB
bool truncated
""", _STD_DEPS)

SCHEMAS: dict[str, str] = {
    "sensor_msgs/msg/JointState": JOINT_STATE,
    "tf2_msgs/msg/TFMessage": TF_MESSAGE,
    "ilqarm_msgs/msg/Problem": PROBLEM,
    "ilqarm_msgs/msg/SolverIteration": SOLVER_ITERATION,
    "ilqarm_msgs/msg/Plan": PLAN,
    "ilqarm_msgs/msg/CheckReport": CHECK_REPORT,
    "ilqarm_msgs/msg/ExecutionEvent": EXECUTION_EVENT,
    "ilqarm_msgs/msg/TrackingError": TRACKING_ERROR,
    "ilqarm_msgs/msg/ExecutionResult": EXECUTION_RESULT,
    "ilqarm_msgs/msg/ExecutionClock": EXECUTION_CLOCK,
    "ilqarm_msgs/msg/ArmSafety": ARM_SAFETY,
    "ilqarm_msgs/msg/ServiceRequest": SERVICE_REQUEST,
    "ilqarm_msgs/msg/ServiceReply": SERVICE_REPLY,
}

# --- topics ------------------------------------------------------------------------------------

TOPIC_PROBLEM = "/ilqarm/problem"
TOPIC_ITERATION = "/ilqarm/planner/iteration"
TOPIC_PLAN = "/ilqarm/plan"
TOPIC_SPLICED = "/ilqarm/plan/spliced"  # every re-solved plan spliced in while moving (issue 16)
TOPIC_CHECK = "/ilqarm/execution/check"
TOPIC_EVENTS = "/ilqarm/execution/events"
TOPIC_TRACKING = "/ilqarm/execution/tracking_error"
TOPIC_RESULT = "/ilqarm/execution/result"
TOPIC_CLOCK = "/ilqarm/execution/clock"
TOPIC_SAFETY = "/ilqarm/execution/safety"
TOPIC_SERVICE_REQUEST = "/ilqarm/service/request"
TOPIC_SERVICE_REPLY = "/ilqarm/service/reply"
TOPIC_TF_PLANNED = "/ilqarm/planned/tf"
TOPIC_TF_COMMANDED = "/ilqarm/commanded/tf"
TOPIC_TF_MEASURED = "/tf"
TF_FRAME_PREFIX = {"planned": "planned/", "commanded": "commanded/", "measured": ""}
WORLD_FRAME = "world"


def joint_state_topic(arm: str, kind: str) -> str:
    return f"/ilqarm/{arm}/joint_states/{kind}"


# --- builders ----------------------------------------------------------------------------------

def stamp(t_s: float) -> dict[str, int]:
    """builtin_interfaces/Time from seconds (>= 0; clamped: the CDR decoder reads sec unsigned)."""
    ns = max(0, int(round(t_s * 1e9)))
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


def stamp_ns(t_ns: int) -> dict[str, int]:
    ns = max(0, int(t_ns))
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


def stamp_to_s(st: Any) -> float:
    return float(st.sec) + float(st.nanosec) * 1e-9


def header(t_s: float, frame_id: str = "") -> dict[str, Any]:
    return {"stamp": stamp(t_s), "frame_id": frame_id}


def flat(a: Any) -> list[float]:
    return np.asarray(a, dtype=float).ravel().tolist()


def finite_or_nan(v: Any) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return math.nan
    return f


def joint_state(hdr: dict, names: Sequence[str], q: Any, qd: Any) -> dict[str, Any]:
    return {"header": hdr, "name": list(names), "position": flat(q), "velocity": flat(qd),
            "effort": []}


def tf_message(hdr: dict, frames: Sequence[tuple[str, np.ndarray]]) -> dict[str, Any]:
    """tf2_msgs/TFMessage: ``header.frame_id`` -> each (child frame, 4x4 pose)."""
    quats = quaternions_xyzw(np.array([T[:3, :3] for _, T in frames])) if frames else []
    transforms = []
    for (child, T), (x, y, z, w) in zip(frames, np.asarray(quats).tolist()):
        transforms.append({
            "header": hdr, "child_frame_id": child,
            "transform": {"translation": {"x": float(T[0, 3]), "y": float(T[1, 3]), "z": float(T[2, 3])},
                          "rotation": {"x": x, "y": y, "z": z, "w": w}}})
    return {"transforms": transforms}


def quaternions_xyzw(R: np.ndarray) -> np.ndarray:
    """Unit quaternions (x, y, z, w) of rotation matrices (..., 3, 3) -> (..., 4)."""
    R = np.asarray(R, dtype=float)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    # Shepperd: of the four ways to recover the quaternion, use the best conditioned one
    cand = np.stack([1 + tr, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    k = np.argmax(cand, axis=-1)
    s = np.sqrt(np.maximum(np.take_along_axis(cand, k[..., None], -1)[..., 0], 1e-300)) * 2
    d21, d02, d10 = R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]
    s01, s02, s12 = R[..., 0, 1] + R[..., 1, 0], R[..., 0, 2] + R[..., 2, 0], R[..., 1, 2] + R[..., 2, 1]
    inv, quarter = 1.0 / s, 0.25 * s
    options = np.stack([  # (..., 4 ways, xyzw)
        np.stack([d21 * inv, d02 * inv, d10 * inv, quarter], -1),
        np.stack([quarter, s01 * inv, s02 * inv, d21 * inv], -1),
        np.stack([s01 * inv, quarter, s12 * inv, d02 * inv], -1),
        np.stack([s02 * inv, s12 * inv, quarter, d10 * inv], -1)], -2)
    q = np.take_along_axis(options, k[..., None, None], -2)[..., 0, :]
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


# --- fast CDR encoders for the high-rate messages ----------------------------------------------
#
# At 500 Hz per arm, commanded and measured joint states, tracking errors and link frames are
# ~2,600 messages/s; mcap_ros2's generic encoder walks the message dict field by field
# (~35 us per JointState), which the recorder's thread would spend holding the GIL next to the
# control loop. These encoders have a static layout (the strings and array lengths of a
# recording never change, so every alignment pad is known up front) and pack the numbers with
# one struct call per run of numbers (~3 us). tests/test_recording.py checks that they produce
# exactly the bytes mcap_ros2's encoder produces for the same schema and message.

_CDR_LE_HEADER = b"\x00\x01\x00\x00"


class CdrTemplate:
    """A CDR (little-endian, XCDR1 as ROS 2 writes it) encoder for one fixed layout.

    Build it with ``const_*`` (values baked in) and ``var_*`` (numbers supplied to ``encode``)
    in field order; ``encode(values)`` takes the variable numbers, flat, in that order."""

    def __init__(self):
        self._segments: list = []  # bytes, or [format, count]
        self._off = 0  # offset after the 4-byte encapsulation header (CDR aligns from there)

    def _const(self, data: bytes) -> None:
        if self._segments and isinstance(self._segments[-1], bytearray):
            self._segments[-1] += data
        else:
            self._segments.append(bytearray(data))
        self._off += len(data)

    def _pad(self, size: int) -> None:
        pad = (-self._off) % size
        if not pad:
            return
        if self._segments and isinstance(self._segments[-1], list):
            self._segments[-1][0] += "x" * pad
            self._off += pad
        else:
            self._const(b"\0" * pad)

    def _var(self, code: str, size: int, n: int = 1) -> None:
        self._pad(size)
        if not (self._segments and isinstance(self._segments[-1], list)):
            self._segments.append(["<", 0])
        seg = self._segments[-1]
        seg[0] += code * n  # after the first, every element is aligned already
        seg[1] += n
        self._off += size * n

    def const_u32(self, v: int) -> CdrTemplate:
        self._pad(4)
        self._const(_struct.pack("<I", v))
        return self

    def const_str(self, s: str) -> CdrTemplate:
        b = s.encode() + b"\0"
        self.const_u32(len(b))
        self._const(b)
        return self

    def const_strs(self, items: Sequence[str]) -> CdrTemplate:
        self.const_u32(len(items))
        for s in items:
            self.const_str(s)
        return self

    def var_i32(self) -> CdrTemplate:
        self._var("i", 4)
        return self

    def var_u32(self) -> CdrTemplate:
        self._var("I", 4)
        return self

    def var_f64(self, n: int = 1) -> CdrTemplate:
        if n:
            self._var("d", 8, n)
        return self

    def var_f64s(self, n: int) -> CdrTemplate:
        """A float64[] of length n (its length is constant)."""
        self.const_u32(n)
        return self.var_f64(n)

    def header(self, frame_id: str = "") -> CdrTemplate:
        return self.var_i32().var_u32().const_str(frame_id)

    def build(self) -> CdrTemplate:
        parts = []
        for seg in self._segments:
            if isinstance(seg, bytearray):
                parts.append(bytes(seg))
            else:
                parts.append((_struct.Struct(seg[0]).pack, seg[1]))
        self._parts = parts
        return self

    def encode(self, values: Sequence[float]) -> bytes:
        out = [_CDR_LE_HEADER]
        i = 0
        for part in self._parts:
            if isinstance(part, bytes):
                out.append(part)
            else:
                pack, n = part
                out.append(pack(*values[i:i + n]))
                i += n
        return b"".join(out)


def _sec_nsec(t_ns: int) -> tuple[int, int]:
    ns = max(0, int(t_ns))
    return ns // 1_000_000_000, ns % 1_000_000_000


class FastEncoders:
    """Cached templates for JointState, TFMessage and TrackingError of one recording."""

    def __init__(self, joint_names: Sequence[str]):
        self.joint_names = tuple(joint_names)
        self._cache: dict[tuple, CdrTemplate] = {}

    def joint_state(self, t_ns: int, q: Sequence[float], qd: Sequence[float]) -> bytes:
        n = len(self.joint_names)
        key = ("js", n)
        tpl = self._cache.get(key)
        if tpl is None:
            tpl = (CdrTemplate().header("").const_strs(self.joint_names).var_f64s(n).var_f64s(n)
                   .const_u32(0).build())
            self._cache[key] = tpl
        sec, nsec = _sec_nsec(t_ns)
        return tpl.encode((sec, nsec, *q, *qd))

    def tf(self, t_ns: int, frame_id: str, children: Sequence[str], poses: np.ndarray) -> bytes:
        """TFMessage: ``frame_id`` -> children[i] at poses[i] (4x4)."""
        key = ("tf", frame_id, tuple(children))
        tpl = self._cache.get(key)
        if tpl is None:
            tpl = CdrTemplate().const_u32(len(children))
            for child in children:
                tpl.header(frame_id).const_str(child).var_f64(3).var_f64(4)
            tpl.build()
            self._cache[key] = tpl
        sec, nsec = _sec_nsec(t_ns)
        poses = np.asarray(poses, dtype=float)
        quat = quaternions_xyzw(poses[:, :3, :3])
        per = np.empty((len(children), 9))
        per[:, 0], per[:, 1] = sec, nsec
        per[:, 2:5] = poses[:, :3, 3]
        per[:, 5:9] = quat
        values = per.tolist()
        flat_values = []
        for row in values:
            row[0], row[1] = sec, nsec  # ints for the struct's i / I
            flat_values.extend(row)
        return tpl.encode(flat_values)

    def tracking_error(self, t_ns: int, phase: str, arm_names: Sequence[str], dof: int,
                       error: Sequence[float], max_abs: Sequence[float],
                       state_age: Sequence[float]) -> bytes:
        key = ("te", phase, tuple(arm_names), dof)
        tpl = self._cache.get(key)
        if tpl is None:
            n = len(arm_names)
            tpl = (CdrTemplate().header("").const_str(phase).const_strs(arm_names).const_u32(dof)
                   .var_f64s(n * dof).var_f64s(n).var_f64s(n).build())
            self._cache[key] = tpl
        sec, nsec = _sec_nsec(t_ns)
        return tpl.encode((sec, nsec, *error, *max_abs, *state_age))
