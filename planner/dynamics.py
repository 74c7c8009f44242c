"""Joint-space double integrator of N arms: the state is [q_1, qd_1, ..., q_N, qd_N].

Each arm's control is its joint accelerations, held constant over a step (zero-order hold):
``q' = q + qd dt + 1/2 u dt^2``, ``qd' = qd + u dt``. This is the paper's
``x(t+1) = x(t) + f(x, u) dt`` with f the exact integral of the continuous double integrator
over the step, so the motion between knots (constant acceleration) is exactly what the
validator samples and the executor interpolates.
"""

from __future__ import annotations

import numpy as np

from .robot import DOF


def state_index(n_arms: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices of every arm's q (N, 6) and qd (N, 6) in the global state vector."""
    base = np.arange(n_arms)[:, None] * 2 * DOF + np.arange(DOF)[None, :]
    return base, base + DOF


def system_matrices(n_arms: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """A (n, n) and B (n, N*6) of the linear, time-invariant dynamics."""
    n = 2 * DOF * n_arms
    iq, iv = state_index(n_arms)
    A = np.eye(n)
    A[iq.ravel(), iv.ravel()] = dt
    B = np.zeros((n, DOF * n_arms))
    cols = np.arange(DOF * n_arms)
    B[iq.ravel(), cols] = 0.5 * dt * dt
    B[iv.ravel(), cols] = dt
    return A, B


def split_state(X: np.ndarray, n_arms: int) -> tuple[np.ndarray, np.ndarray]:
    """(..., n) states -> q (..., N, 6), qd (..., N, 6)."""
    Y = X.reshape(X.shape[:-1] + (n_arms, 2, DOF))
    return Y[..., 0, :], Y[..., 1, :]


def join_state(q: np.ndarray, qd: np.ndarray) -> np.ndarray:
    """q, qd (..., N, 6) -> (..., n) states."""
    return np.stack([q, qd], axis=-2).reshape(q.shape[:-2] + (-1,))


def rollout_open_loop(x0: np.ndarray, U: np.ndarray, dt: float, n_arms: int) -> np.ndarray:
    """States (T+1, n) for controls U (T, N*6), vectorized: a double integrator is two cumsums."""
    q0, v0 = split_state(x0, n_arms)
    u = U.reshape(U.shape[0], n_arms, DOF)
    v = np.concatenate([v0[None], v0[None] + np.cumsum(u, axis=0) * dt])
    dq = v[:-1] * dt + 0.5 * u * dt * dt
    q = np.concatenate([q0[None], q0[None] + np.cumsum(dq, axis=0)])
    return join_state(q, v)


def rest_to_rest_profile(steps: int, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Scalar s(t) from 0 to 1, at rest at both ends, with linearly varying acceleration.

    This is the minimum-acceleration (cubic) rest-to-rest motion, discretized so the double
    integrator lands exactly on s = 1, s' = 0. Returns s (T+1,), s' (T+1,), s'' (T,).
    """
    tau = (np.arange(steps) + 0.5) / steps
    acc = 6.0 - 12.0 * tau  # antisymmetric: the velocity returns to zero exactly
    vel = np.concatenate([[0.0], np.cumsum(acc) * dt])
    pos = np.concatenate([[0.0], np.cumsum(vel[:-1] * dt + 0.5 * acc * dt * dt)])
    scale = 1.0 / pos[-1]
    return pos * scale, vel * scale, acc * scale
