"""planner.lq_game: the feedback Nash strategies are mutual best responses.

The check is independent of lq_game.py's algebra: for each player i, the other players'
feedback laws du_j = -P_j dx - alpha_j are folded into the dynamics and into player i's cost,
and player i's single-agent affine LQR is solved by plain dynamic programming written here.
Its optimal gains must be exactly player i's equilibrium gains.
"""

from __future__ import annotations

import numpy as np
import pytest

from planner.lq_game import LQGame, solve_lq_game


def _psd(rng, n: int, rank: int | None = None, scale: float = 1.0) -> np.ndarray:
    M = rng.normal(size=(n, rank or n))
    return scale * M @ M.T / (rank or n)


def random_game(rng, n: int, m: int, N: int, T: int, cross: bool = True,
                time_varying: bool = False) -> LQGame:
    """A random N-player game in the general form: R (T,N,N,m,m), r (T,N,N,m)."""
    def dyn():
        A = np.eye(n) + 0.3 * rng.normal(size=(n, n))
        B = rng.normal(size=(n, N * m))
        return A, B
    if time_varying:
        pairs = [dyn() for _ in range(T)]
        A = np.array([p[0] for p in pairs])
        B = np.array([p[1] for p in pairs])
    else:
        A, B = dyn()
    Q = np.array([[_psd(rng, n, rank=max(1, n // 2)) for _ in range(N)] for _ in range(T + 1)])
    l = rng.normal(size=(T + 1, N, n))
    R = np.zeros((T, N, N, m, m))
    r = np.zeros((T, N, N, m))
    for t in range(T):
        for i in range(N):
            for j in range(N):
                if i == j:
                    R[t, i, j] = _psd(rng, m) + 0.5 * np.eye(m)
                    r[t, i, j] = rng.normal(size=m)
                elif cross:
                    R[t, i, j] = _psd(rng, m, rank=1, scale=0.5)
                    r[t, i, j] = rng.normal(size=m)
    return LQGame(A=A, B=B, Q=Q, l=l, R=R, r=r)


def _At(M, t, ndim):
    return M[t] if M.ndim == ndim + 1 else M


def best_response(game: LQGame, P: np.ndarray, alpha: np.ndarray, i: int):
    """Player i's optimal affine feedback (K_t, k_t), u_i = -K_t x - k_t, with every other
    player j fixed to u_j = -P_j x - alpha_j; by backward dynamic programming on the value
    function V_t(x) = 1/2 x'S x + s'x (+ const)."""
    T, N = game.horizon, game.n_players
    m = game.B.shape[-1] // N
    own = slice(i * m, (i + 1) * m)
    others = [j for j in range(N) if j != i]
    S, s = game.Q[T, i].copy(), game.l[T, i].copy()
    K = np.empty((T, m, game.Q.shape[-1]))
    k = np.empty((T, m))
    for t in range(T - 1, -1, -1):
        A, B = _At(game.A, t, 2), _At(game.B, t, 2)
        # closed-loop dynamics with the others' laws: x' = A_cl x + B_i u_i + c
        A_cl, c = A.copy(), np.zeros(A.shape[0])
        Qx, lx = game.Q[t, i].copy(), game.l[t, i].copy()
        for j in others:
            cols = slice(j * m, (j + 1) * m)
            Pj, aj = P[t, cols], alpha[t, cols]
            A_cl -= B[:, cols] @ Pj
            c -= B[:, cols] @ aj
            # 1/2 u_j'R_ij u_j + r_ij'u_j with u_j = -(Pj x + aj)
            Rij, rij = game.R[t, i, j], game.r[t, i, j]
            Qx += Pj.T @ Rij @ Pj
            lx += Pj.T @ Rij @ aj - Pj.T @ rij
        Bi = B[:, own]
        Rii, rii = game.R[t, i, i], game.r[t, i, i]
        # Q-function of (x, u_i): quadratic in u with Huu, linear coupling Hux, gradient hu.
        Huu = Rii + Bi.T @ S @ Bi
        Hux = Bi.T @ S @ A_cl
        hu = rii + Bi.T @ (S @ c + s)
        K[t] = np.linalg.solve(Huu, Hux)
        k[t] = np.linalg.solve(Huu, hu)
        # V_t(x) = min_u Q(x, u)
        Hxx = Qx + A_cl.T @ S @ A_cl
        hx = lx + A_cl.T @ (S @ c + s)
        S = Hxx - Hux.T @ K[t]
        S = 0.5 * (S + S.T)
        s = hx - Hux.T @ k[t]
    return K, k, S, s


def own_only(game: LQGame) -> LQGame:
    N = game.n_players
    idx = np.arange(N)
    return LQGame(A=game.A, B=game.B, Q=game.Q, l=game.l, R=game.R[:, idx, idx].copy(),
                  r=game.r[:, idx, idx].copy())


@pytest.mark.parametrize("N, n, m, T, cross, time_varying", [
    (2, 4, 2, 8, True, False),
    (3, 5, 2, 6, True, False),
    (2, 3, 1, 10, True, True),
    (3, 4, 1, 5, False, False),
])
def test_strategies_are_best_responses(rng, N, n, m, T, cross, time_varying):
    game = random_game(rng, n, m, N, T, cross=cross, time_varying=time_varying)
    strat = solve_lq_game(game)
    assert strat.P.shape == (T, N * m, n) and strat.alpha.shape == (T, N * m)
    assert strat.Z.shape == (N, n, n) and strat.zeta.shape == (N, n)
    assert np.all(np.isfinite(strat.P)) and np.all(np.isfinite(strat.alpha))
    for i in range(N):
        K, k, S0, s0 = best_response(game, strat.P, strat.alpha, i)
        rows = slice(i * m, (i + 1) * m)
        scale = 1.0 + np.abs(strat.P).max()
        np.testing.assert_allclose(strat.P[:, rows], K, atol=1e-8 * scale, rtol=0)
        np.testing.assert_allclose(strat.alpha[:, rows], k, atol=1e-8 * (1 + np.abs(k).max()), rtol=0)
        # and the players' value functions at t = 0 are the best-response value functions
        np.testing.assert_allclose(strat.Z[i], S0, atol=1e-8 * (1 + np.abs(S0).max()), rtol=0)
        np.testing.assert_allclose(strat.zeta[i], s0, atol=1e-8 * (1 + np.abs(s0).max()), rtol=0)


def test_cross_terms_and_linear_terms_matter(rng):
    # The test above would be vacuous if the cross and linear terms did not change the answer.
    game = random_game(rng, 4, 2, 2, 6)
    base = solve_lq_game(game)
    no_cross = LQGame(**{**game.__dict__, "R": game.R * np.eye(2)[None, :, :, None, None],
                         "r": game.r * np.eye(2)[None, :, :, None]})
    no_lin = LQGame(**{**game.__dict__, "r": game.r * np.eye(2)[None, :, :, None] * 0.0})
    assert not np.allclose(solve_lq_game(no_cross).P, base.P, atol=1e-6)
    assert not np.allclose(solve_lq_game(no_cross).alpha, base.alpha, atol=1e-6)
    assert not np.allclose(solve_lq_game(no_lin).alpha, base.alpha, atol=1e-6)
    # the value functions differ when the cross terms are dropped
    assert not np.allclose(solve_lq_game(no_cross).Z, base.Z, atol=1e-6)


@pytest.mark.parametrize("N", [2, 3])
def test_own_only_form_equals_general_form_without_cross_terms(rng, N):
    game = random_game(rng, 5, 2, N, 7, cross=False)
    general = solve_lq_game(game)
    compact = solve_lq_game(own_only(game))
    for field in ("P", "alpha", "Z", "zeta"):
        np.testing.assert_allclose(getattr(compact, field), getattr(general, field),
                                   atol=1e-11, rtol=1e-11)


def test_time_invariant_equals_broadcast_time_varying(rng):
    game = random_game(rng, 4, 2, 2, 5)
    T = game.horizon
    tiled = LQGame(A=np.repeat(game.A[None], T, 0), B=np.repeat(game.B[None], T, 0), Q=game.Q,
                   l=game.l, R=game.R, r=game.r)
    a, b = solve_lq_game(game), solve_lq_game(tiled)
    np.testing.assert_allclose(a.P, b.P, atol=1e-12)
    np.testing.assert_allclose(a.alpha, b.alpha, atol=1e-12)


def test_single_player_is_lqr(rng):
    game = random_game(rng, 4, 2, 1, 8)
    strat = solve_lq_game(game)
    K, k, S0, s0 = best_response(game, strat.P, strat.alpha, 0)
    np.testing.assert_allclose(strat.P, K, atol=1e-9)
    np.testing.assert_allclose(strat.alpha, k, atol=1e-9)


# --- brute force: open-loop deviations never pay ---------------------------------------------

def _player_cost(game: LQGame, i: int, X: np.ndarray, U: np.ndarray) -> float:
    T, N = game.horizon, game.n_players
    m = U.shape[1] // N
    cost = 0.0
    for t in range(T + 1):
        cost += 0.5 * X[t] @ game.Q[t, i] @ X[t] + game.l[t, i] @ X[t]
    for t in range(T):
        for j in range(N):
            u = U[t, j * m:(j + 1) * m]
            cost += 0.5 * u @ game.R[t, i, j] @ u + game.r[t, i, j] @ u
    return float(cost)


def _closed_loop(game: LQGame, strat, x0: np.ndarray, i: int, deviation: np.ndarray):
    """Everyone plays the equilibrium feedback, except that player i adds ``deviation``
    (T, m) open loop on top of the controls of its *equilibrium trajectory*."""
    T, N = game.horizon, game.n_players
    m = strat.P.shape[1] // N
    rows = slice(i * m, (i + 1) * m)
    # player i's equilibrium open-loop controls
    x = x0.copy()
    u_star = np.empty((T, m))
    for t in range(T):
        u = -strat.P[t] @ x - strat.alpha[t]
        u_star[t] = u[rows]
        x = _At(game.A, t, 2) @ x + _At(game.B, t, 2) @ u
    X = np.empty((T + 1, x0.size))
    U = np.empty((T, N * m))
    X[0] = x = x0
    for t in range(T):
        u = -strat.P[t] @ x - strat.alpha[t]  # the others keep reacting to the state
        u[rows] = u_star[t] + deviation[t]
        U[t] = u
        x = _At(game.A, t, 2) @ x + _At(game.B, t, 2) @ u
        X[t + 1] = x
    return X, U


@pytest.mark.parametrize("N", [2, 3])
def test_open_loop_deviations_never_decrease_own_cost(rng, N):
    n, m, T = 3, 1, 4
    game = random_game(rng, n, m, N, T)
    strat = solve_lq_game(game)
    x0 = rng.normal(size=n)
    for i in range(N):
        X, U = _closed_loop(game, strat, x0, i, np.zeros((T, m)))
        base = _player_cost(game, i, X, U)
        # the equilibrium trajectory is player i's optimum: zero gradient ...
        h = 1e-6
        grad = np.empty((T, m))
        for t in range(T):
            for a in range(m):
                dev = np.zeros((T, m))
                dev[t, a] = h
                up = _player_cost(game, i, *_closed_loop(game, strat, x0, i, dev))
                down = _player_cost(game, i, *_closed_loop(game, strat, x0, i, -dev))
                grad[t, a] = (up - down) / (2 * h)
                assert up >= base - 1e-12 and down >= base - 1e-12
        np.testing.assert_allclose(grad, 0.0, atol=1e-6)
        # ... and every perturbation, small or large, costs player i more
        for scale in (1e-3, 1e-1, 1.0, 10.0):
            for _ in range(30):
                dev = rng.normal(scale=scale, size=(T, m))
                cost = _player_cost(game, i, *_closed_loop(game, strat, x0, i, dev))
                assert cost >= base - 1e-9 * (1 + abs(base))
                if scale >= 1e-1:
                    assert cost > base


def test_a_wrong_strategy_is_not_a_best_response(rng):
    # Control for the brute-force test: perturb player 0's feed-forward and the same check finds
    # a profitable deviation (so the test above can fail).
    n, m, T, N = 3, 1, 4, 2
    game = random_game(rng, n, m, N, T)
    strat = solve_lq_game(game)
    strat.alpha = strat.alpha.copy()
    strat.alpha[:, 0] += 0.3
    x0 = rng.normal(size=n)
    X, U = _closed_loop(game, strat, x0, 0, np.zeros((T, m)))
    base = _player_cost(game, 0, X, U)
    h = 1e-6
    grad = np.zeros((T, m))
    for t in range(T):
        dev = np.zeros((T, m))
        dev[t, 0] = h
        grad[t, 0] = (_player_cost(game, 0, *_closed_loop(game, strat, x0, 0, dev))
                      - _player_cost(game, 0, *_closed_loop(game, strat, x0, 0, -dev))) / (2 * h)
    assert np.abs(grad).max() > 1e-2
    better = _player_cost(game, 0, *_closed_loop(game, strat, x0, 0, -1e-3 * grad))
    assert better < base


# --- the compiled recursion for the arms' double integrator -----------------------------------

def double_integrator_game(rng, N: int, T: int, cross: bool, dt: float = 0.1) -> LQGame:
    """A random game on the N-arm double integrator (6 controls per arm), flagged so that
    solve_lq_game takes the structured, compiled recursion."""
    from planner.dynamics import system_matrices

    n, m = 12 * N, 6
    A, B = system_matrices(N, dt)
    game = random_game(rng, n, m, N, T, cross=cross)
    Q = game.Q * 1e2  # the planner's costs are large against the controls'
    return LQGame(A=A, B=B, Q=Q, l=game.l * 10, R=game.R, r=game.r,
                  double_integrator_dt=dt)


@pytest.mark.parametrize("N, cross", [(1, False), (2, False), (2, True), (3, True)])
def test_structured_recursion_equals_dense_and_is_a_nash_equilibrium(rng, N, cross):
    from planner import lq_game

    game = double_integrator_game(rng, N, 12, cross)
    if not cross:
        game = own_only(game)
    game.double_integrator_dt = 0.1
    fast = lq_game._solve_double_integrator(game)
    dense = lq_game._solve_dense(game)
    assert fast is not None
    for field in ("P", "alpha", "Z", "zeta"):
        a, b = getattr(fast, field), getattr(dense, field)
        np.testing.assert_allclose(a, b, atol=1e-9 * (1 + np.abs(b).max()), rtol=0)
    general = game
    if not cross:  # best_response reads the general form
        idx = np.arange(N)
        R = np.zeros(game.R.shape[:2] + (N,) + game.R.shape[2:])
        r = np.zeros(game.r.shape[:2] + (N,) + game.r.shape[2:])
        R[:, idx, idx], r[:, idx, idx] = game.R, game.r
        general = LQGame(A=game.A, B=game.B, Q=game.Q, l=game.l, R=R, r=r)
    for i in range(N):
        K, k, _, _ = best_response(general, fast.P, fast.alpha, i)
        rows = slice(6 * i, 6 * (i + 1))
        np.testing.assert_allclose(fast.P[:, rows], K, atol=1e-8 * (1 + np.abs(K).max()), rtol=0)
        np.testing.assert_allclose(fast.alpha[:, rows], k, atol=1e-8 * (1 + np.abs(k).max()), rtol=0)


def arm_contact_game(rng, N: int, T: int, contacts: list[tuple[int, int, int]], dt: float = 0.1) -> LQGame:
    """A game on the N-arm double integrator with the arm game's structure: each player's
    cost on its own arm (own-only control costs, the terminal cost too), plus, at each listed
    (step, arm a, arm b), a term both players a and b pay that couples the two arms."""
    from planner.dynamics import system_matrices

    n, m = 12 * N, 6
    A, B = system_matrices(N, dt)
    Q, l = np.zeros((T + 1, N, n, n)), np.zeros((T + 1, N, n))
    coupled = np.zeros((T + 1, N, N), dtype=bool)
    for t in range(T + 1):
        for i in range(N):
            own = slice(12 * i, 12 * i + 12)
            Q[t, i, own, own] = 1e2 * _psd(rng, 12, rank=6)
            l[t, i, own] = 10 * rng.normal(size=12)
    for t, a, b in contacts:
        both = np.r_[12 * a:12 * a + 12, 12 * b:12 * b + 12]
        term = 1e2 * _psd(rng, 24, rank=3)
        for i in (a, b):
            Q[t, i][np.ix_(both, both)] += term
        coupled[t, a, b] = True
    R = np.array([[_psd(rng, m) + 0.5 * np.eye(m) for _ in range(N)] for _ in range(T)])
    r = rng.normal(size=(T, N, m))
    return LQGame(A=A, B=B, Q=Q, l=l, R=R, r=r, double_integrator_dt=dt, coupled=coupled)


@pytest.mark.parametrize("N, contacts", [
    (2, []),  # never in contact: two one-arm games at every step
    (3, [(9, 0, 2)]),  # one contact late: arms 0 and 2 one game before it, 1 alone throughout
    (4, [(3, 0, 1), (6, 2, 3), (8, 1, 2)]),  # groups that merge going backward
    (4, [(12, 0, 1)]),  # a contact at the terminal knot
])
def test_recursion_by_groups_of_arms_in_contact_equals_the_dense_one(rng, N, contacts):
    """The compiled recursion solves each group of arms coupled from a step on as its own game
    (LQGame.coupled): the same strategies and value functions as the dense recursion over
    the whole state, and no arm's strategy reads an arm it is not coupled with."""
    from planner import lq_game

    T = 12
    game = arm_contact_game(rng, N, T, contacts)
    grouped = lq_game.solve_lq_game(game)
    dense = lq_game._solve_dense(game)
    for field in ("P", "alpha", "Z", "zeta"):
        a, b = getattr(grouped, field), getattr(dense, field)
        np.testing.assert_allclose(a, b, atol=1e-9 * (1 + np.abs(b).max()), rtol=0)
    # before any contact (going backward), each arm's gains read its own state only
    last = max((t for t, _, _ in contacts), default=-1)
    for t in range(last + 1, T):
        for i in range(N):
            rows, others = slice(6 * i, 6 * i + 6), np.r_[0:12 * i, 12 * i + 12:12 * N]
            assert not np.any(grouped.P[t, rows][:, others])
    # the game without the structure (coupled unknown) solves to the same
    unknown = lq_game.solve_lq_game(LQGame(A=game.A, B=game.B, Q=game.Q, l=game.l, R=game.R, r=game.r,
                                           double_integrator_dt=0.1))
    np.testing.assert_allclose(unknown.P, dense.P, atol=1e-9 * (1 + np.abs(dense.P).max()), rtol=0)


def test_recursion_over_a_long_horizon_stays_the_dense_one(rng):
    """76 steps (a 7.6 s plan) with the arms in contact at three late steps: the compiled
    recursion's value functions stay symmetric, so its strategies stay the dense recursion's
    to rounding (updating whole rows without mirroring them let an asymmetric part grow
    backward in time, and the strategies drift away from the dense recursion's)."""
    from planner import lq_game

    game = arm_contact_game(rng, 2, 76, [(49, 0, 1), (50, 0, 1), (51, 0, 1)])
    grouped, dense = lq_game.solve_lq_game(game), lq_game._solve_dense(game)
    np.testing.assert_allclose(grouped.P, dense.P, atol=1e-9 * np.abs(dense.P).max(), rtol=0)
    np.testing.assert_array_equal(grouped.Z, grouped.Z.transpose(0, 2, 1))


def test_structured_recursion_reports_a_singular_system():
    from planner import lq_game

    N, T = 2, 3
    game = LQGame(A=np.empty(0), B=np.empty(0), Q=np.zeros((T + 1, N, 24, 24)),
                  l=np.zeros((T + 1, N, 24)), R=np.zeros((T, N, 6, 6)), r=np.zeros((T, N, 6)),
                  double_integrator_dt=0.1)
    assert lq_game._solve_double_integrator(game) is None  # zero Hessians: no unique solution


def test_strategy_rollout_follows_the_dynamics(rng):
    from planner.dynamics import system_matrices
    from planner.kernels import double_integrator_rollout

    N, T, dt = 2, 7, 0.1
    A, B = system_matrices(N, dt)
    P, alpha = rng.normal(size=(T, 12, 24)), rng.normal(size=(T, 12))
    X, U = rng.normal(size=(T + 1, 24)), rng.normal(size=(T, 12))
    Xn, Un = np.empty_like(X), np.empty_like(U)
    double_integrator_rollout(dt, P, alpha, X, U, 0.5, Xn, Un)
    x = X[0]
    for t in range(T):  # the same rollout with dense matrices
        u = U[t] - P[t] @ (x - X[t]) - 0.5 * alpha[t]
        np.testing.assert_allclose(Un[t], u, atol=1e-12)
        x = A @ x + B @ u
        np.testing.assert_allclose(Xn[t + 1], x, atol=1e-12)
