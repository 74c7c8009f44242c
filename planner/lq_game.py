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
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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


def solve_lq_game(game: LQGame) -> LQStrategy:
    T, N = game.horizon, game.n_players
    n = game.Q.shape[-1]
    nm = game.B.shape[-1]
    m = nm // N
    own_only = game.R.ndim == 4
    P_out = np.empty((T, nm, n))
    a_out = np.empty((T, nm))
    Z = game.Q[T].copy()
    zeta = game.l[T].copy()
    players = np.arange(N)
    for t in range(T - 1, -1, -1):
        A, B = _at(game.A, t, 2), _at(game.B, t, 2)
        Bt = B.T.reshape(N, m, n)  # B_i' for each player
        BZ = Bt @ Z  # (N, m, n): B_i' Z_i
        S = (BZ @ B).reshape(nm, nm)  # block row i: B_i' Z_i [B_1 ... B_N]
        R_t, r_t = game.R[t], game.r[t]
        R_own = R_t if own_only else R_t[players, players]
        r_own = r_t if own_only else r_t[players, players]
        for i in range(N):
            S[i * m:(i + 1) * m, i * m:(i + 1) * m] += R_own[i]
        rhs = np.empty((nm, n + 1))
        rhs[:, :n] = (BZ @ A).reshape(nm, n)
        rhs[:, n] = (np.einsum("imn,in->im", Bt, zeta) + r_own).reshape(nm)
        try:
            sol = np.linalg.solve(S, rhs)
        except np.linalg.LinAlgError:
            sol = np.linalg.lstsq(S, rhs, rcond=None)[0]
        P, alpha = sol[:, :n], sol[:, n]
        P_out[t], a_out[t] = P, alpha
        F = A - B @ P
        beta = -B @ alpha
        Pb, ab = P.reshape(N, m, n), alpha.reshape(N, m)
        ZF = Z @ F
        Z_beta = Z @ beta  # (N, n)
        if own_only:
            RP = R_own @ Pb  # (N, m, n)
            cross_Z = np.einsum("imn,imk->ink", Pb, RP)
            cross_z = np.einsum("imn,im->in", Pb, np.einsum("imk,ik->im", R_own, ab) - r_own)
        else:
            # sum_j P_j' R_ij P_j and sum_j P_j'(R_ij alpha_j - r_ij) for every player i
            RP = np.einsum("ijab,jbn->ijan", R_t, Pb)
            cross_Z = np.einsum("jam,ijan->imn", Pb, RP)
            cross_z = np.einsum("jam,ija->im", Pb, np.einsum("ijab,jb->ija", R_t, ab) - r_t)
        zeta = np.einsum("nk,in->ik", F, zeta + Z_beta) + game.l[t] + cross_z
        Z = np.swapaxes(F, 0, 1)[None] @ ZF + game.Q[t] + cross_Z
        Z = 0.5 * (Z + np.swapaxes(Z, 1, 2))
    return LQStrategy(P_out, a_out, Z, zeta)
