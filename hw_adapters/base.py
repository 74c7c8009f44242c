"""The one face of every hardware adapter, its watchdog and its command checks.

An adapter drives one arm. The node (or a test) calls, per control cycle::

    adapter.send_command(cmd, recv_ns)   # zero or more times, as commands arrive
    adapter.update(now_ns)               # once: faults, watchdog, setpoint to the hardware
    ... (PyBullet: the cell steps its world here)
    report = adapter.read_state()        # measured state + status, ready to publish

State machine (``AdapterStatus``)::

    IDLE --valid command--> OK --HOLD--> (STOPPING) --> IDLE
    OK / IDLE --stop() or STOP--> STOPPING --at rest--> STOPPED --RESET--> IDLE
    any --fault (watchdog, contact, protective stop, ...)--> FAULT --at rest + RESET--> IDLE

In STOPPING, STOPPED and FAULT every command is refused (``NOT_ACCEPTING``): an old motion is
never resumed; only a RESET (at rest) re-enables commands, and the next stream has to start at
the measured state.

Defence in depth (``check_command``): a command is applied only if its positions are within the
joint limits, its velocities and accelerations within the limits (plus ``limit_tolerance``),
its positions within ``start_tolerance`` of the measured state when it starts a stream, within
``max_deviation`` of the measured state always, and no further from the previous command than
the velocity limit allows in the time between their stamps (plus one control period).
Refused commands are counted by reason in ``stats`` and the last one is named in the report.

Watchdog: while streaming (OK), no valid command for ``watchdog_ms`` (default 50) -> FAULT
"watchdog" and a synchronized stop. Between commands (a late packet) the setpoint is
extrapolated from the last command (with its acceleration for up to two periods, then at
constant velocity) until the watchdog fires. The watchdog counts the adapter loop's running time: a gap
between two ``update`` calls longer than 5 periods is this host's stall, not the sender's
silence (``loop_stalls``).

Stopping: unless the hardware brakes by itself (UR servoStop), the adapter streams a synchronized
braking profile from the current setpoint: every joint's velocity falls linearly to zero at the
same time, the fastest joint at ``stop_deceleration`` (default twice the planning acceleration
limit), so the arm stops on the path it was following.
"""

from __future__ import annotations

import abc
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from planner.robot import DOF, ArmLimits, load_arm_model

from .loop_stalls import LoopStalls
from .protocol import (
    AdapterStatus,
    ControlCode,
    ControlRequest,
    DropReason,
    FaultCode,
    JointCommand,
    JointStateReport,
    ReceiveStats,
    RuntimeState,
    SafetyMode,
    StateFlags,
    validate_name,
)

Clock = Callable[[], int]


def default_limits() -> ArmLimits:
    return load_arm_model().limits


@dataclass(frozen=True)
class AdapterConfig:
    """Settings shared by every adapter (all overridable from the node's command line)."""

    control_rate_hz: float = 500.0
    watchdog_ms: float = 50.0
    stop_deceleration: float | None = None  # rad/s^2 of the fastest joint; None: 2 x limits.acceleration
    start_tolerance: float = 0.05  # rad, first command of a stream vs measured position
    max_deviation: float = 0.25  # rad, any command vs measured position
    limit_tolerance: float = 0.01  # relative slack on velocity / acceleration limits
    position_tolerance: float = 1e-6  # rad slack on position limits
    rest_velocity: float = 0.01  # rad/s: below this on every joint the arm is at rest
    max_extrapolation_periods: float = 2.0  # use the command's acceleration this long

    def __post_init__(self):
        if not self.control_rate_hz > 0:
            raise ValueError("control_rate_hz must be positive")
        if not self.watchdog_ms > 0:
            raise ValueError("watchdog_ms must be positive")
        if self.stop_deceleration is not None and not self.stop_deceleration > 0:
            raise ValueError("stop_deceleration must be positive")
        for name in ("start_tolerance", "max_deviation", "limit_tolerance", "position_tolerance",
                     "rest_velocity", "max_extrapolation_periods"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0")

    @property
    def period_s(self) -> float:
        return 1.0 / self.control_rate_hz


class CommandResult(NamedTuple):
    accepted: bool
    reason: DropReason | None = None
    detail: str = ""


class Watchdog:
    """Fires when no valid command arrived for ``timeout_ms`` while armed, counted in the
    control loop's running time when the loop notes its cycles in ``stalls`` (``loop_stalls``:
    a loop that was not scheduled does not blame the sender for its own stall)."""

    def __init__(self, timeout_ms: float = 50.0, clock: Clock = time.monotonic_ns,
                 stalls: LoopStalls | None = None):
        if not timeout_ms > 0:
            raise ValueError("timeout_ms must be positive")
        self.timeout_ns = int(round(timeout_ms * 1e6))
        self.clock = clock
        self.stalls = stalls
        self.last_kick_ns: int | None = None
        self._stalled_at_kick = 0

    @property
    def timeout_ms(self) -> float:
        return self.timeout_ns / 1e6

    @property
    def armed(self) -> bool:
        return self.last_kick_ns is not None

    def kick(self, now_ns: int | None = None) -> None:
        """A valid command arrived (arms the watchdog if it was not)."""
        self.last_kick_ns = self.clock() if now_ns is None else int(now_ns)
        self._stalled_at_kick = self.stalls.total_ns if self.stalls is not None else 0

    def disarm(self) -> None:
        self.last_kick_ns = None

    def elapsed_ns(self, now_ns: int | None = None) -> int:
        if self.last_kick_ns is None:
            return 0
        now = self.clock() if now_ns is None else int(now_ns)
        if self.stalls is None:
            return now - self.last_kick_ns
        return self.stalls.silence_ns(self.last_kick_ns, self._stalled_at_kick, now)

    def expired(self, now_ns: int | None = None) -> bool:
        return self.armed and self.elapsed_ns(now_ns) > self.timeout_ns


def check_command(cmd: JointCommand, limits: ArmLimits, *, limit_tolerance: float = 0.01,
                  position_tolerance: float = 1e-6) -> tuple[DropReason, str] | None:
    """Position / velocity / acceleration limits of one command (None: within the limits)."""
    q, qd, qdd = np.asarray(cmd.q), np.asarray(cmd.qd), np.asarray(cmd.qdd)
    low = limits.position_lower - position_tolerance
    high = limits.position_upper + position_tolerance
    bad = np.flatnonzero((q < low) | (q > high))
    if bad.size:
        j = int(bad[0])
        return DropReason.LIMIT_POSITION, (f"joint {j} q={q[j]:.4f} outside "
                                           f"[{limits.position_lower[j]:.4f}, {limits.position_upper[j]:.4f}]")
    vmax = limits.velocity * (1.0 + limit_tolerance)
    bad = np.flatnonzero(np.abs(qd) > vmax)
    if bad.size:
        j = int(bad[0])
        return DropReason.LIMIT_VELOCITY, f"joint {j} qd={qd[j]:.3f} > {limits.velocity[j]:.3f}"
    amax = limits.acceleration * (1.0 + limit_tolerance)
    bad = np.flatnonzero(np.abs(qdd) > amax)
    if bad.size:
        j = int(bad[0])
        return DropReason.LIMIT_ACCELERATION, f"joint {j} qdd={qdd[j]:.3f} > {limits.acceleration[j]:.3f}"
    return None


class Adapter(abc.ABC):
    """Base of every adapter: the face, the state machine, the watchdog and the checks.

    Subclasses implement the ``_hw_*`` hooks for their hardware.
    """

    simulated: bool = False

    def __init__(self, arm: str, limits: ArmLimits | None = None,
                 config: AdapterConfig | None = None, clock: Clock = time.monotonic_ns):
        self.arm = validate_name(arm, "arm")
        self.limits = limits if limits is not None else default_limits()
        self.config = config or AdapterConfig()
        self.clock = clock
        # (a cycle further than 5 periods from the last: this loop's own stall, as dt's clamp)
        self.stalls = LoopStalls(int(5 * self.config.period_s * 1e9))
        self.watchdog = Watchdog(self.config.watchdog_ms, clock, self.stalls)
        self.stats = ReceiveStats()
        self.stop_deceleration = float(self.config.stop_deceleration
                                       or 2.0 * float(np.min(self.limits.acceleration)))
        self.connected = False
        self.status = AdapterStatus.IDLE
        self.fault = FaultCode.NONE
        self.fault_message = ""
        self.stop_reason = ""
        self.last_rejection = ""
        self._state_seq = 0
        # last accepted command
        self._cmd: JointCommand | None = None
        self._cmd_recv_ns = 0
        self._cmd_apply_ns = 0
        self._streaming = False
        # setpoint last sent to the hardware, and the braking profile
        self._sp_q = np.zeros(DOF)
        self._sp_qd = np.zeros(DOF)
        self._braking = False  # streaming a software braking profile
        self._hw_braking = False  # the hardware brakes by itself (UR servoStop)
        self._brake_decel = np.zeros(DOF)
        self._after_stop = AdapterStatus.STOPPED
        self._last_update_ns: int | None = None
        self._q_meas = np.zeros(DOF)
        self._qd_meas = np.zeros(DOF)

    # ----- hardware hooks ---------------------------------------------------------------------

    @abc.abstractmethod
    def _hw_connect(self) -> None: ...

    @abc.abstractmethod
    def _hw_disconnect(self) -> None: ...

    @abc.abstractmethod
    def _hw_measure(self) -> tuple[np.ndarray, np.ndarray]:
        """Measured (q, qd)."""

    @abc.abstractmethod
    def _hw_servo(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> None:
        """Track this setpoint during the coming control period."""

    def _hw_hold(self, q: np.ndarray) -> None:
        """Keep the arm still at ``q`` (called every cycle while not moving)."""
        self._hw_servo(q, np.zeros(DOF), np.zeros(DOF))

    def _hw_stop(self, deceleration: float) -> bool:
        """Begin a stop. Return True if the hardware decelerates by itself (no braking setpoints)."""
        return False

    def _hw_poll(self) -> tuple[FaultCode, str] | None:
        """A hardware fault seen now, if any."""
        return None

    def _hw_speed_scaling(self) -> float:
        return 1.0

    def _hw_safety(self) -> tuple[SafetyMode, RuntimeState, float]:
        """The robot's safety mode, program (runtime) state and speed slider (0..1), as last
        read (``read_state`` reports them; faults come from ``_hw_poll``)."""
        return SafetyMode.NORMAL, RuntimeState.PLAYING, 1.0

    def _hw_reset(self) -> str | None:
        """Prepare the hardware to accept commands again; an error text if it cannot."""
        return None

    # ----- the face ---------------------------------------------------------------------------

    def connect(self) -> None:
        """Connect to the hardware; the adapter is IDLE, holding the measured position."""
        if self.connected:
            return
        self._hw_connect()
        self.connected = True
        q, qd = self._measure()
        self._sp_q, self._sp_qd = q.copy(), np.zeros(DOF)
        self.status = AdapterStatus.IDLE
        self.fault, self.fault_message, self.stop_reason = FaultCode.NONE, "", ""
        self._braking = self._hw_braking = False
        self._streaming = False
        self.watchdog.disarm()
        self._last_update_ns = None
        self.stalls.restart()

    def disconnect(self) -> None:
        """Stop and release the hardware. For a smooth stop, ``stop()`` and ``update()`` until
        the report says AT_REST first (the node does); a UR decelerates by itself (servoStop)."""
        if not self.connected:
            return
        try:
            if self.status in (AdapterStatus.OK, AdapterStatus.IDLE):
                self.stop("disconnect")
        finally:
            self.connected = False
            self.watchdog.disarm()
            self._hw_disconnect()

    def send_command(self, cmd: JointCommand, recv_ns: int | None = None) -> CommandResult:
        """Check one command and, if it passes, make it the setpoint (never applies a bad one)."""
        now = self.clock() if recv_ns is None else int(recv_ns)
        result = self._check(cmd)
        if not result.accepted:
            self.stats.drop(result.reason, result.detail)
            self.last_rejection = f"rejected {result.reason.name.lower()}: {result.detail}"
            return result
        self.stats.accept()
        self._cmd = cmd
        self._cmd_recv_ns = now
        self._cmd_apply_ns = self.clock()
        if not self._streaming:
            self._streaming = True
        self.status = AdapterStatus.OK
        self.last_rejection = ""
        self.watchdog.kick(now)
        return result

    def control(self, request: ControlRequest | ControlCode) -> CommandResult:
        """Handle RESET / HOLD / STOP."""
        code = request.request if isinstance(request, ControlRequest) else ControlCode(request)
        if isinstance(request, ControlRequest) and request.arm != self.arm:
            self.stats.drop(DropReason.WRONG_ARM, f"{request.arm!r} on {self.arm!r}")
            return CommandResult(False, DropReason.WRONG_ARM, request.arm)
        if code == ControlCode.RESET:
            error = self.reset()
            if error:
                self.stats.drop(DropReason.NOT_ACCEPTING, error)
                return CommandResult(False, DropReason.NOT_ACCEPTING, error)
        elif code == ControlCode.HOLD:
            self.hold()
        else:
            self.stop("stop requested")
        return CommandResult(True)

    def stop(self, reason: str = "stop") -> None:
        """Decelerate to rest (synchronized), then STOPPED; commands refused until ``reset``."""
        if not self.connected or self.status in (AdapterStatus.STOPPED, AdapterStatus.FAULT):
            return
        self.stop_reason = reason
        self._begin_stop(AdapterStatus.STOPPED)

    def hold(self) -> None:
        """End of a command stream: come to rest and become IDLE (watchdog disarmed)."""
        if not self.connected or self.status not in (AdapterStatus.OK, AdapterStatus.IDLE):
            return
        self.stop_reason = "hold"
        self._begin_stop(AdapterStatus.IDLE)

    def reset(self) -> str | None:
        """Clear a stop or a fault (only at rest). Returns an error text if refused."""
        if not self.connected:
            return "not connected"
        if self.status in (AdapterStatus.IDLE, AdapterStatus.OK):
            return None
        if self._braking or self._hw_braking or self.status == AdapterStatus.STOPPING:
            return "still stopping"
        if not self._at_rest():
            return "not at rest"
        error = self._hw_reset()
        if error:
            return error
        q, _ = self._measure()
        self._sp_q, self._sp_qd = q.copy(), np.zeros(DOF)
        self.status = AdapterStatus.IDLE
        self.fault, self.fault_message, self.stop_reason, self.last_rejection = FaultCode.NONE, "", "", ""
        self._streaming = False
        self._cmd = None
        self.watchdog.disarm()
        return None

    def raise_fault(self, code: FaultCode, message: str) -> None:
        """Enter FAULT (first fault wins the message) and stop the arm."""
        if self.status == AdapterStatus.FAULT:
            return
        self.fault, self.fault_message = FaultCode(code), message
        was_braking = self._braking or self._hw_braking
        self.status = AdapterStatus.FAULT
        self._streaming = False
        self.watchdog.disarm()
        if not was_braking:
            self._start_braking()

    def update(self, now_ns: int | None = None) -> None:
        """One control cycle: hardware faults, watchdog, and this cycle's setpoint."""
        if not self.connected:
            return
        now = self.clock() if now_ns is None else int(now_ns)
        dt = self.config.period_s
        if self._last_update_ns is not None:
            dt = min(max((now - self._last_update_ns) * 1e-9, 0.0), 5 * self.config.period_s)
        self._last_update_ns = now
        self.stalls.cycle(now)
        self._measure()
        fault = self._hw_poll()
        if fault is not None:
            self.raise_fault(*fault)
        if self.status == AdapterStatus.OK and self.watchdog.expired(now):
            self.raise_fault(FaultCode.WATCHDOG,
                             f"watchdog: no valid command for {self.watchdog.timeout_ms:g} ms")
        if self.status == AdapterStatus.OK:
            q, qd, qdd = self._setpoint(now)
            self._sp_q, self._sp_qd = q, qd
            self._hw_servo(q, qd, qdd)
        elif self._braking:
            self._brake_step(dt)
        elif self._hw_braking:
            if np.all(np.abs(self._qd_meas) < self.config.rest_velocity):
                self._hw_braking = False
                self._sp_q = self._q_meas.copy()
                self._finish_stop()
        else:
            self._sp_qd = np.zeros(DOF)
            self._hw_hold(self._sp_q)

    def read_state(self) -> JointStateReport:
        """The measured state and the adapter's status, as the wire report."""
        q, qd = self._measure()
        scaling = self._safe_speed_scaling()
        safety_mode, runtime_state, fraction = self._safe_safety()
        flags = StateFlags(0)
        if self._at_rest():
            flags |= StateFlags.AT_REST
        if scaling < 0.999:
            flags |= StateFlags.SPEED_SCALED
        if self.watchdog.armed:
            flags |= StateFlags.WATCHDOG_ARMED
        if self.simulated:
            flags |= StateFlags.SIMULATED
        if self.status == AdapterStatus.FAULT:
            message = self.fault_message
        elif self.status in (AdapterStatus.STOPPING, AdapterStatus.STOPPED):
            message = self.stop_reason
        elif scaling < 0.999:
            message = f"speed scaling {scaling:.2f}"
        else:
            message = self.last_rejection
        self._state_seq += 1
        cmd = self._cmd
        return JointStateReport(
            arm=self.arm, seq=self._state_seq, stamp_ns=self.clock(), q=q, qd=qd,
            status=self.status, fault=self.fault, message=message, flags=flags,
            speed_scaling=scaling, cmd_seq=cmd.seq if cmd else 0,
            cmd_stamp_ns=cmd.stamp_ns if cmd else 0, cmd_recv_ns=self._cmd_recv_ns if cmd else 0,
            accepted=self.stats.accepted, dropped=self.stats.dropped, rejected=self.stats.rejected,
            safety_mode=safety_mode, runtime_state=runtime_state, target_speed_fraction=fraction)

    @property
    def accepting(self) -> bool:
        return self.connected and self.status in (AdapterStatus.IDLE, AdapterStatus.OK)

    @property
    def setpoint(self) -> tuple[np.ndarray, np.ndarray]:
        return self._sp_q.copy(), self._sp_qd.copy()

    # ----- internals --------------------------------------------------------------------------

    def _measure(self) -> tuple[np.ndarray, np.ndarray]:
        try:
            q, qd = self._hw_measure()
            q, qd = np.asarray(q, dtype=float), np.asarray(qd, dtype=float)
            ok = q.shape == (DOF,) and qd.shape == (DOF,) and bool(np.all(np.isfinite(q)) and np.all(np.isfinite(qd)))
            error = "" if ok else "non-finite or malformed measurement"
        except Exception as exc:  # noqa: BLE001 - a failing read must not stop the loop
            ok, error = False, f"measurement failed: {exc}"
        if ok:
            self._q_meas, self._qd_meas = q, qd
        elif self.connected and self.status != AdapterStatus.FAULT:
            self.raise_fault(FaultCode.INTERNAL, error)  # keeps reporting the last good values
        return self._q_meas, self._qd_meas

    def _safe_speed_scaling(self) -> float:
        try:
            s = float(self._hw_speed_scaling())
        except Exception:  # noqa: BLE001 - a report must not fail
            return 0.0
        return s if np.isfinite(s) else 0.0

    def _safe_safety(self) -> tuple[SafetyMode, RuntimeState, float]:
        """``_hw_safety`` made reportable: an unknown mode or state is UNDEFINED_SAFETY_MODE /
        STOPPED, the slider is clipped to [0, 1] (0 if not finite), a failing hook reports all
        three as unknown."""
        try:
            mode, runtime, fraction = self._hw_safety()
            fraction = float(fraction)
        except Exception:  # noqa: BLE001 - a report must not fail
            return SafetyMode.UNDEFINED_SAFETY_MODE, RuntimeState.STOPPED, 0.0
        try:
            mode = SafetyMode(int(mode))
        except (TypeError, ValueError):
            mode = SafetyMode.UNDEFINED_SAFETY_MODE
        try:
            runtime = RuntimeState(int(runtime))
        except (TypeError, ValueError):
            runtime = RuntimeState.STOPPED
        fraction = min(max(fraction, 0.0), 1.0) if np.isfinite(fraction) else 0.0
        return mode, runtime, fraction

    def _at_rest(self) -> bool:
        return (not self._braking and not self._hw_braking and self.status != AdapterStatus.STOPPING
                and bool(np.all(np.abs(self._qd_meas) < self.config.rest_velocity)))

    def _check(self, cmd: JointCommand) -> CommandResult:
        if not isinstance(cmd, JointCommand):
            return CommandResult(False, DropReason.WRONG_TYPE, type(cmd).__name__)
        if cmd.arm != self.arm:
            return CommandResult(False, DropReason.WRONG_ARM, f"{cmd.arm!r} on {self.arm!r}")
        if not self.accepting:
            state = "disconnected" if not self.connected else self.status.name
            return CommandResult(False, DropReason.NOT_ACCEPTING, state)
        if self._streaming and self._cmd is not None and cmd.seq <= self._cmd.seq:
            return CommandResult(False, DropReason.STALE, f"seq {cmd.seq} <= {self._cmd.seq}")
        bad = check_command(cmd, self.limits, limit_tolerance=self.config.limit_tolerance,
                            position_tolerance=self.config.position_tolerance)
        if bad is not None:
            return CommandResult(False, *bad)
        q = np.asarray(cmd.q)
        dev = np.abs(q - self._q_meas)
        j = int(np.argmax(dev))
        if not self._streaming:
            if dev[j] > self.config.start_tolerance:
                return CommandResult(False, DropReason.DEVIATION,
                                     f"stream start joint {j} {dev[j]:.3f} rad from measured")
        else:
            if dev[j] > self.config.max_deviation:
                return CommandResult(False, DropReason.DEVIATION,
                                     f"joint {j} {dev[j]:.3f} rad from measured")
            if self._cmd is not None:
                dt = max((cmd.stamp_ns - self._cmd.stamp_ns) * 1e-9, 0.0) + self.config.period_s
                step = np.abs(q - np.asarray(self._cmd.q))
                allowed = self.limits.velocity * (1.0 + self.config.limit_tolerance) * dt + 1e-6
                bad_j = np.flatnonzero(step > allowed)
                if bad_j.size:
                    k = int(bad_j[0])
                    return CommandResult(False, DropReason.DEVIATION,
                                         f"joint {k} jumps {step[k]:.3f} rad in {dt * 1e3:.1f} ms")
        return CommandResult(True)

    def _setpoint(self, now: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        cmd = self._cmd
        q, qd, qdd = np.asarray(cmd.q), np.asarray(cmd.qd), np.asarray(cmd.qdd)
        tau = max((now - self._cmd_apply_ns) * 1e-9, 0.0)
        if tau == 0.0:
            return q.copy(), qd.copy(), qdd.copy()
        t_acc = min(tau, self.config.max_extrapolation_periods * self.config.period_s)
        q_e = q + qd * t_acc + 0.5 * qdd * t_acc * t_acc
        qd_e = qd + qdd * t_acc
        rest = tau - t_acc
        if rest > 0:  # a late command: keep going at constant velocity until the watchdog fires
            q_e = q_e + qd_e * rest
            return q_e, qd_e, np.zeros(DOF)
        return q_e, qd_e, qdd.copy()

    def _begin_stop(self, after: AdapterStatus) -> None:
        self._after_stop = after
        self._streaming = False
        self.watchdog.disarm()
        if np.all(np.abs(self._sp_qd) < 1e-9) and not (self._braking or self._hw_braking):
            # already still: no braking needed
            self._sp_qd = np.zeros(DOF)
            try:
                self._hw_stop(self.stop_deceleration)
            except Exception as exc:  # noqa: BLE001 - the arm is still; report, do not fail
                self.stop_reason = f"{self.stop_reason} (stop call failed: {exc})"
            self.status = after
            return
        self.status = AdapterStatus.STOPPING
        if not (self._braking or self._hw_braking):
            self._start_braking()

    def _start_braking(self) -> None:
        hardware_brakes = False
        try:
            hardware_brakes = bool(self._hw_stop(self.stop_deceleration))
        except Exception as exc:  # noqa: BLE001 - keep stopping whatever the driver does
            self.fault_message = self.fault_message or f"stop failed: {exc}"
        if hardware_brakes:  # the robot decelerates itself; wait until it is at rest
            self._braking = False
            self._hw_braking = True
            self._sp_qd = np.zeros(DOF)
            self._sp_q = self._q_meas.copy()
            return
        v = self._sp_qd
        vmax = float(np.max(np.abs(v)))
        if vmax < 1e-9:
            self._braking = False
            self._sp_qd = np.zeros(DOF)
            self._finish_stop()
            return
        t_stop = vmax / self.stop_deceleration
        self._brake_decel = np.abs(v) / t_stop
        self._braking = True

    def _brake_step(self, dt: float) -> None:
        v = self._sp_qd
        dv = self._brake_decel * dt
        v_new = np.where(np.abs(v) <= dv, 0.0, v - np.sign(v) * dv)
        self._sp_q = self._sp_q + 0.5 * (v + v_new) * dt
        self._sp_qd = v_new
        self._hw_servo(self._sp_q, self._sp_qd, -np.sign(v) * self._brake_decel * (v_new != 0))
        if np.all(v_new == 0.0):
            self._braking = False
            self._finish_stop()

    def _finish_stop(self) -> None:
        if self.status == AdapterStatus.FAULT:
            return
        if self.status == AdapterStatus.STOPPING or self.status in (AdapterStatus.OK, AdapterStatus.IDLE):
            self.status = self._after_stop
