"""Feedback Nash equilibrium of a finite-horizon, N-player, discrete-time LQ game.

Dynamics ``dx' = A dx + sum_j B_j du_j``; player i minimizes
``sum_t 1/2 dx'Q_i dx + l_i'dx + sum_j (1/2 du_j'R_ij du_j + r_ij'du_j)`` plus a terminal
``1/2 dx'Q_i(T) dx + l_i(T)'dx``. The equilibrium strategies are ``du_i = -P_i dx - alpha_i``
(Basar & Olsder, Dynamic Noncooperative Game Theory, Cor. 6.1; ilqgames' solver).

At every step, backward from the horizon, each player's first-order condition is linear in
all players' gains; stacking them gives one (non-symmetric) system S [P, alpha] = Y that is
solved once for both right-hand sides. Then the players' value functions
``1/2 dx'Z_i dx + zeta_i'dx`` are propagated through the closed loop F = A - sum_j B_j P_j,
keeping the cross terms R_ij (j != i) and the control gradients r_ij.

Structure. With decoupled dynamics (each arm its own double integrator) and own-only control
costs, player i's value function involves only the arms some player's cost couples with arm i
at a later step (in the arm game: the arms in contact with it, directly or through others).
Backward from the horizon such arms form groups that only merge; each step is then one small
game per group (``kernels.double_integrator_riccati``), exactly the same strategies.
Arms are in contact at few steps of a plan, so most steps are N games of one arm: the
recursion's O(N^4) per step becomes about O(N) there.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import kernels


@dataclass
class LQGame:
    """Matrices of an LQ game with N players of m controls each and state dimension n.

    A: (n, n) or (T, n, n); B: (n, N*m) or (T, n, N*m), player i's columns i*m:(i+1)*m.
    Q: (T+1, N, n, n), l: (T+1, N, n) -- index T is the terminal cost.
    R: (T, N, N, m, m) and r: (T, N, N, m) with R[t, i, j] player i's Hessian in u_j; or, when
    no player's cost depends on another's control, R: (T, N, m, m), r: (T, N, m) (own only).
    """

    A: np.ndarray
    B: np.ndarray
    Q: np.ndarray
    l: np.ndarray
    R: np.ndarray
    r: np.ndarray
    # Set when A, B are the arms' double integrator (``dynamics.system_matrices`` with this
    # dt, 6 controls per player): small games then take the compiled, structured recursion.
    double_integrator_dt: float | None = None
    # (T+1, N, N) bool, optional: which arms some player's cost couples at each step (Q_i's
    # off-diagonal arm blocks; the arms in contact). Known, the double-integrator recursion
    # solves each group of arms coupled from a step on as its own game (kernels.py).
    coupled: np.ndarray | None = None

    @property
    def horizon(self) -> int:
        return self.Q.shape[0] - 1

    @property
    def n_players(self) -> int:
        return self.Q.shape[1]


@dataclass
class LQStrategy:
    """Feedback Nash strategies: du(t) = -P(t) dx(t) - alpha(t), stacked over players."""

    P: np.ndarray  # (T, N*m, n)
    alpha: np.ndarray  # (T, N*m)
    Z: np.ndarray  # (N, n, n) value-function Hessians at t = 0
    zeta: np.ndarray  # (N, n) value-function gradients at t = 0


def _at(M: np.ndarray, t: int, ndim: int) -> np.ndarray:
    return M[t] if M.ndim == ndim + 1 else M


# Up to this many players the compiled recursion (kernels.py) is faster than the dense numpy
# one below on a game whose couplings are not known (all arms coupled at every step); with
# more, the dense products' BLAS calls win (measured 2026-12-13 on games taken from ring2/3/4
# plans: 0.77 vs 2.33 ms, 2.85 vs 3.57 ms, 9.8 vs 6.1 ms per solve). With the couplings known
# (``LQGame.coupled``, as the planner's games have them) the compiled recursion by groups wins
# for any number (2026-12-24, `python tools/bench_arms.py --compare`: 0.30 vs 0.62, 0.56 vs
# 2.12, 1.11 vs 4.94 ms per solve for 2 / 3 / 4 arms; BENCHMARKS.md).
STRUCTURED_MAX_PLAYERS = 3


def solve_lq_game(game: LQGame) -> LQStrategy:
    """Feedback Nash strategies of ``game`` (see the module docstring)."""
    grouped = game.coupled is not None and game.R.ndim == 4
    if game.double_integrator_dt is not None and (grouped or game.n_players <= STRUCTURED_MAX_PLAYERS):
        strategy = _solve_double_integrator(game)
        if strategy is not None:
            return strategy
    return _solve_dense(game)


def _solve_double_integrator(game: LQGame) -> LQStrategy | None:
    """The compiled recursion for the arms' double integrator; None if a step is singular."""
    T, N = game.horizon, game.n_players
    n, m = game.Q.shape[-1], kernels.DOF
    if game.R.ndim == 4:  # own-only form -> general form with empty cross terms
        idx = np.arange(N)
        R, r = np.zeros((T, N, N, m, m)), np.zeros((T, N, N, m))
        R[:, idx, idx], r[:, idx, idx] = game.R, game.r
        cross = False
    else:
        R, r, cross = np.ascontiguousarray(game.R), np.ascontiguousarray(game.r), True
    if game.coupled is not None and not cross:
        coupled = np.ascontiguousarray(game.coupled, dtype=bool)
    else:  # (cross terms: which players' controls each one's cost involves is not recorded)
        coupled = np.ones((T + 1, N, N), dtype=bool)
    P, alpha = np.empty((T, N * m, n)), np.empty((T, N * m))
    Z, zeta = np.empty((N, n, n)), np.empty((N, n))
    ok = kernels.double_integrator_riccati(
        float(game.double_integrator_dt), np.ascontiguousarray(game.Q, dtype=float),
        np.ascontiguousarray(game.l, dtype=float), R, r, cross, coupled, P, alpha, Z, zeta)
    return LQStrategy(P, alpha, Z, zeta) if ok else None


def _solve_dense(game: LQGame) -> LQStrategy:
    T, N = game.horizon, game.n_players
    n = game.Q.shape[-1]
    nm = game.B.shape[-1]
    m = nm // N
    own_only = game.R.ndim == 4
    time_varying = game.A.ndim == 3 or game.B.ndim == 3
    P_out = np.empty((T, nm, n))
    a_out = np.empty((T, nm))
    Z = game.Q[T].copy()
    zeta = game.l[T][..., None].copy()  # (N, n, 1): column vectors batch through matmul
    players = np.arange(N)
    l_col = game.l[..., None]
    if own_only:
        R_own, r_own = game.R, game.r[..., None]
    else:
        R_own, r_own = game.R[:, players, players], game.r[:, players, players][..., None]
    rhs = np.empty((nm, n + 1))
    for t in range(T - 1, -1, -1):
        if time_varying or t == T - 1:
            A, B = _at(game.A, t, 2), _at(game.B, t, 2)
            Bt = B.T.reshape(N, m, n)  # B_i' for each player
        BZ = Bt @ Z  # (N, m, n): B_i' Z_i
        S = BZ @ B  # (N, m, N*m): block row i of the stacked first-order conditions
        S4 = S.reshape(N, m, N, m)
        S4[players, :, players, :] += R_own[t]
        rhs[:, :n] = (BZ @ A).reshape(nm, n)
        rhs[:, n:] = (Bt @ zeta + r_own[t]).reshape(nm, 1)
        try:
            sol = np.linalg.solve(S.reshape(nm, nm), rhs)
        except np.linalg.LinAlgError:
            sol = np.linalg.lstsq(S.reshape(nm, nm), rhs, rcond=None)[0]
        P, alpha = sol[:, :n], sol[:, n:]
        P_out[t], a_out[t] = P, alpha[:, 0]
        # Closed loop [F | beta] in one matrix, so F'Z_i F and F'Z_i beta come from one product.
        Fb = np.concatenate([A, np.zeros((n, 1))], axis=1) - B @ sol
        F = Fb[:, :n]
        Ft = F.T
        M = Ft @ (Z @ Fb)  # (N, n, n+1): [F'Z_i F | F'Z_i beta]
        Pb, ab = P.reshape(N, m, n), alpha.reshape(N, m, 1)
        PbT = Pb.transpose(0, 2, 1)
        if own_only:
            # [P_i'R_ii P_i | P_i'(R_ii alpha_i - r_ii)] in one product
            RPa = R_own[t] @ sol.reshape(N, m, n + 1)
            RPa[..., n:] -= r_own[t]
            cross = PbT @ RPa
        else:
            # sum_j P_j' R_ij P_j and sum_j P_j'(R_ij alpha_j - r_ij) for every player i
            R_t = game.R[t]
            cross = np.concatenate([
                np.einsum("jam,ijan->imn", Pb, np.einsum("ijab,jbn->ijan", R_t, Pb)),
                np.einsum("jam,ija->im", Pb, np.einsum("ijab,jb->ija", R_t, ab[..., 0])
                          - game.r[t])[..., None]], axis=2)
        zeta = Ft @ zeta + M[..., n:] + l_col[t] + cross[..., n:]
        Z = M[..., :n] + game.Q[t] + cross[..., :n]
        if t % 10 == 0:  # symmetric in exact arithmetic; trim the rounding drift now and then
            Z = 0.5 * (Z + Z.transpose(0, 2, 1))
    return LQStrategy(P_out, a_out, Z, zeta[..., 0])
