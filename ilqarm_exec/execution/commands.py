"""The stream of commands, computed before the first one goes out, and their wire bytes.

``CommandTable``: every command of an execution (the plan's Ruckig interpolation on the control
grid, then the final approach) as one array, sampleable at a fractional plan tick when the plan
clock is scaled (``clock``). ``CommandFrames``: the JointCommand messages of every arm, built
by patching per-arm templates.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence

import numpy as np

from hw_adapters import protocol
from hw_adapters.protocol import JointCommand
from planner.robot import DOF

from .interpolate import PlanInterpolator, final_approach


class CommandFrames:
    """JointCommand wire messages of every arm, built by patching per-arm templates.

    The header and the arm's name are encoded once by ``JointCommand.encode`` (so validated);
    a tick then writes only ``seq``, ``stamp_ns`` and the 18 floats (q, qd, qdd, already
    little-endian doubles in a ``CommandTable``): 1-3 us per arm instead of 10-30 us for
    building and validating a ``JointCommand``. The bytes are identical (tests compare them)."""

    _SEQ_STAMP = struct.Struct("<Qq")
    _SEQ_OFFSET = protocol.HEADER.size + protocol.NAME_BYTES
    _VALUES_OFFSET = _SEQ_OFFSET + _SEQ_STAMP.size
    VALUES_BYTES = 3 * DOF * 8

    def __init__(self, arm_names: Sequence[str]):
        zero = (0.0,) * DOF
        self._buffers = [bytearray(JointCommand(a, 0, 0, zero).encode()) for a in arm_names]
        if JointCommand.LAYOUT.size != self._VALUES_OFFSET - protocol.HEADER.size + self.VALUES_BYTES:
            raise RuntimeError("JointCommand layout changed: update CommandFrames")

    def frame(self, a: int, seq: int, stamp_ns: int, values) -> bytes:
        """Arm ``a``'s message; ``values``: 144 bytes of q, qd, qdd (little-endian f64)."""
        buf = self._buffers[a]
        self._SEQ_STAMP.pack_into(buf, self._SEQ_OFFSET, seq, stamp_ns)
        buf[self._VALUES_OFFSET:] = values
        return bytes(buf)


class CommandTable:
    """Every command of a stream computed before the first one is sent: the plan's Ruckig
    interpolation on the control grid, then the final approach onto the goal, as one
    (ticks, arms, 3, 6) little-endian float64 array (q, qd, qdd per arm), so a tick is only
    "encode + put". Tick i commands t = i / rate; after the last row the arms hold it."""

    def __init__(self, interp: PlanInterpolator, goal_q: np.ndarray, limits, names: Sequence[str],
                 reuse: CommandTable | None = None, reuse_until_s: float = 0.0):
        """``reuse``, ``reuse_until_s``: the table of a plan whose stream is this one's before
        plan time ``reuse_until_s`` (a splice: the running plan's, before the segment ending at
        the splice knot - 1): those rows are copied instead of sampled again."""
        period = interp.period
        n_plan = 0
        while n_plan * period < interp.duration:  # the plan's ticks: t < duration
            n_plan += 1
        self.approach = final_approach(*interp.sample(interp.duration), goal_q, limits, names)
        n_approach = 0
        while (n_approach - 1) * period < self.approach.duration:  # through the first t >= end
            n_approach += 1
        rows = np.empty((n_plan + n_approach, len(names), 3, DOF), dtype="<f8")
        kept = 0
        if reuse is not None and math.isclose(reuse.period, period) and reuse.rows.shape[1:] == rows.shape[1:]:
            while kept < min(n_plan, reuse.approach_start) and kept * period < reuse_until_s - 1e-9:
                kept += 1
            rows[:kept] = reuse.rows[:kept]
        self.reused_rows = kept
        for i in range(kept, n_plan):
            rows[i, :, 0], rows[i, :, 1], rows[i, :, 2] = interp.sample(i * period)
        for j in range(n_approach):
            rows[n_plan + j, :, 0], rows[n_plan + j, :, 1], rows[n_plan + j, :, 2] = \
                self.approach.sample(j * period)
        if not np.all(np.isfinite(rows)):
            raise ValueError("the interpolated commands contain NaN or infinite values")
        self.rows = rows
        self.period = period
        self.approach_start = n_plan  # first tick of the final approach
        self._bytes = memoryview(rows).cast("B")
        self._arms = len(names)
        self._row_bytes = self._arms * CommandFrames.VALUES_BYTES

    def __len__(self) -> int:
        return len(self.rows)

    def values(self, i: int) -> list[memoryview]:
        """Per arm, the wire bytes of its q, qd, qdd at tick ``i`` (views, no copy)."""
        n, start = CommandFrames.VALUES_BYTES, i * self._row_bytes
        return [self._bytes[start + a * n:start + (a + 1) * n] for a in range(self._arms)]

    def planned(self, u: float) -> np.ndarray:
        """The planned (arms, 3, 6) q, p', p'' at fractional tick ``u`` (linear between rows:
        at 500 Hz that is within a * period^2 / 8 ~ 3e-6 rad of the Ruckig profile)."""
        last = len(self.rows) - 1
        k = min(int(u), last)
        f = u - k
        if f <= 0.0 or k == last:
            return self.rows[k]
        return self.rows[k] + f * (self.rows[k + 1] - self.rows[k])

    def planned_jerk(self, u: float) -> np.ndarray:
        """The planned jerk (arms, 6) around tick ``u``: a difference of two rows' accelerations."""
        k = max(min(int(u), len(self.rows) - 2), 0)
        if len(self.rows) < 2:
            return np.zeros((self._arms, DOF))
        return (self.rows[k + 1, :, 2] - self.rows[k, :, 2]) / self.period

    def scaled(self, u: float, rate: float, rate_dot: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The command at plan tick ``u`` when plan time runs at ``rate`` (changing at
        ``rate_dot`` per second): q = p, qd = r p', qdd = r^2 p'' + rd p' (see ``clock``)."""
        row = self.planned(u)
        return row[:, 0].copy(), rate * row[:, 1], rate * rate * row[:, 2] + rate_dot * row[:, 1]


class PlanClockStream:
    """The command table read on the shared plan clock (``clock.ScaledClock``): ``u`` is the
    plan time in ticks; ``command()`` is the command for now, ``advance(target)`` moves the
    clock's rate toward ``target`` (the slowest arm's speed scaling) and the plan time on by
    one tick (more after missed ticks). At full speed ``u`` stays whole and ``command()`` is a
    precomputed row as it is (``row()`` says which)."""

    def __init__(self, table: CommandTable, clock):
        self.table, self.clock = table, clock
        self.u = 0.0
        self.last = len(table) - 1

    @property
    def tick(self) -> int:
        """The table row the plan time is in (the last one once past the end)."""
        return min(int(self.u), self.last)

    @property
    def at_end(self) -> bool:
        return self.u >= self.last

    @property
    def plan_time_s(self) -> float:
        return self.u * self.table.period

    def row(self) -> int | None:
        """The row to send unchanged (full speed on a whole tick), else None."""
        k = self.tick
        return k if self.clock.state.full_speed and self.u == k else None

    def command(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        k = self.row()
        if k is not None:
            rows = self.table.rows
            return rows[k, :, 0], rows[k, :, 1], rows[k, :, 2]
        st = self.clock.state
        return self.table.scaled(min(self.u, float(self.last)), st.rate, st.rate_dot)

    def skip(self, ticks: int) -> None:
        """Missed ticks: the plan time moves on at the current rate."""
        self.u = min(self.u + self.clock.state.rate * ticks, float(self.last))

    def advance(self, target: float) -> None:
        clock = self.clock
        before = clock.state.rate
        if not (clock.state.full_speed and target >= 1.0):
            row = self.table.planned(self.u)
            clock.step(target, row[:, 1], row[:, 2], self.table.planned_jerk(self.u))
        self.u = min(self.u + 0.5 * (before + clock.state.rate), float(self.last))
