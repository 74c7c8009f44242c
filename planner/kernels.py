"""Compiled inner loops (numba) of the ILQ game for the arms' double-integrator dynamics:
the Riccati recursion, the strategy rollout, and the assembly of the players' cost derivatives
(``add_pair_penalties``, ``add_joint_terms``).

The Riccati recursion and the strategy rollout are sequential in time with small matrices
(24 x 24 for two arms), where numpy's per-call overhead costs as much as the arithmetic. Here
they are plain loops that also use the structure of the dynamics: with the state ordered
[q_1, qd_1, ..., q_N, qd_N] and ``q' = q + dt qd + h u``, ``qd' = qd + dt u`` (h = dt^2 / 2),
products with A and B are row/column additions instead of dense matrix products. That cuts
the arithmetic of one backward step by about three times against the dense recursion
(``lq_game.solve_lq_game``, which remains the general solver and the reference in the tests).

Notation as in ``lq_game``: player i's value function is 1/2 dx'Z_i dx + zeta_i'dx; with
G = B'Z_i, H = B'Z_i B, GA = B'Z_i A and g = B'zeta_i, the stacked first-order conditions of
all players are solved for [P | alpha], and

    Z_i  <- A'Z_i A + Q_i + P'(H P - GA) - GA'P + sum_j P_j'R_ij P_j
    zeta <- A'zeta_i + l_i - GA'alpha - P'(g - H alpha) + sum_j P_j'(R_ij alpha_j - r_ij)

which is F'Z_i F, F'(zeta_i + Z_i beta) for the closed loop F = A - B P, beta = -B alpha,
expanded so that only structured products remain.
"""

from __future__ import annotations

import numpy as np

from .compiled import kernel

DOF = 6  # joints per arm (the state of arm k is [q_k, qd_k], 12 entries)


@kernel()
def lu_solve_inplace(S: np.ndarray, rhs: np.ndarray) -> bool:
    """Solve S X = rhs by Gaussian elimination with partial pivoting, in place (rhs <- X).

    numpy.linalg cannot be called from compiled code without SciPy; the systems here are
    small (6 N unknowns). Returns False when S is singular (a zero pivot), leaving garbage.
    """
    k, c = S.shape[0], rhs.shape[1]
    for j in range(k):
        p, best = j, abs(S[j, j])
        for i in range(j + 1, k):
            if abs(S[i, j]) > best:
                best, p = abs(S[i, j]), i
        if not best > 0.0:  # zero or NaN
            return False
        if p != j:
            for q in range(k):
                S[j, q], S[p, q] = S[p, q], S[j, q]
            for q in range(c):
                rhs[j, q], rhs[p, q] = rhs[p, q], rhs[j, q]
        inv = 1.0 / S[j, j]
        for i in range(j + 1, k):
            f = S[i, j] * inv
            if f != 0.0:
                for q in range(j + 1, k):
                    S[i, q] -= f * S[j, q]
                for q in range(c):
                    rhs[i, q] -= f * rhs[j, q]
    for j in range(k - 1, -1, -1):
        inv = 1.0 / S[j, j]
        for q in range(c):
            s = rhs[j, q]
            for i in range(j + 1, k):
                s -= S[j, i] * rhs[i, q]
            rhs[j, q] = s * inv
    return True


@kernel(fastmath=True)
def _riccati_step(dt: float, Q: np.ndarray, l: np.ndarray, R: np.ndarray, r: np.ndarray,
                  cross: bool, Z: np.ndarray, zeta: np.ndarray, P: np.ndarray, alpha: np.ndarray,
                  work: np.ndarray) -> bool:
    """One backward step of the N-arm double-integrator LQ game, in place: from the value
    functions after the step (Z (N, n, n), zeta (N, n)) to those before it, and the step's
    strategies P (6N, n), alpha (6N). Q (N, n, n), l (N, n), R (N, N, 6, 6), r (N, N, 6): the
    players' cost derivatives at this step. ``work``: scratch of at least ``step_work(N)``."""
    N, n = Q.shape[0], Q.shape[1]
    nm = DOF * N
    h = 0.5 * dt * dt
    o = 0  # scratch, carved into contiguous views
    G = work[o:o + N * nm * n].reshape((N, nm, n))
    o += N * nm * n
    GA = work[o:o + N * nm * n].reshape((N, nm, n))
    o += N * nm * n
    H = work[o:o + N * nm * nm].reshape((N, nm, nm))
    o += N * nm * nm
    g = work[o:o + N * nm].reshape((N, nm))
    o += N * nm
    S = work[o:o + nm * nm].reshape((nm, nm))
    o += nm * nm
    sol = work[o:o + nm * (n + 1)].reshape((nm, n + 1))
    o += nm * (n + 1)
    W = work[o:o + nm * n].reshape((nm, n))
    o += nm * n
    Ha = work[o:o + nm]
    o += nm
    RPa = work[o:o + DOF * (n + 1)].reshape((DOF, n + 1))
    for i in range(N):
        Zi = Z[i]
        for c in range(nm):
            qc = c + DOF * (c // DOF)  # state index of control c's joint position
            for b in range(n):
                G[i, c, b] = h * Zi[qc, b] + dt * Zi[qc + DOF, b]
            g[i, c] = h * zeta[i, qc] + dt * zeta[i, qc + DOF]
        for c in range(nm):
            for c2 in range(nm):
                q2 = c2 + DOF * (c2 // DOF)
                H[i, c, c2] = h * G[i, c, q2] + dt * G[i, c, q2 + DOF]
            for b in range(n):
                GA[i, c, b] = G[i, c, b]
            for c2 in range(nm):
                q2 = c2 + DOF * (c2 // DOF)
                GA[i, c, q2 + DOF] += dt * G[i, c, q2]
        for a in range(DOF):  # player i's first-order conditions
            c = DOF * i + a
            for c2 in range(nm):
                S[c, c2] = H[i, c, c2]
            for b in range(DOF):
                S[c, DOF * i + b] += R[i, i, a, b]
            for b in range(n):
                sol[c, b] = GA[i, c, b]
            sol[c, n] = g[i, c] + r[i, i, a]
    if not lu_solve_inplace(S, sol):
        return False
    for c in range(nm):
        for b in range(n):
            P[c, b] = sol[c, b]
        alpha[c] = sol[c, n]
    for i in range(N):
        Zi = Z[i]
        # W = H P - GA, Ha = H alpha
        for c in range(nm):
            for b in range(n):
                W[c, b] = -GA[i, c, b]
            s = 0.0
            for c2 in range(nm):
                hc = H[i, c, c2]
                for b in range(n):
                    W[c, b] += hc * sol[c2, b]
                s += hc * sol[c2, n]
            Ha[c] = s
        # zeta <- A'zeta + l - GA'alpha - P'(g - H alpha)  (uses the old zeta only)
        for k in range(N):
            for a in range(DOF):
                zeta[i, DOF * (2 * k + 1) + a] += dt * zeta[i, DOF * 2 * k + a]
        for b in range(n):
            zeta[i, b] += l[i, b]
        for c in range(nm):
            al, coef = sol[c, n], g[i, c] - Ha[c]
            for b in range(n):
                zeta[i, b] -= GA[i, c, b] * al + sol[c, b] * coef
        # Z <- A'Z A + Q, in place: columns qd_k += dt q_k, then rows
        for k in range(N):
            for a in range(DOF):
                qc = DOF * 2 * k + a
                for b in range(n):
                    Zi[b, qc + DOF] += dt * Zi[b, qc]
        for k in range(N):
            for a in range(DOF):
                qc = DOF * 2 * k + a
                for b in range(n):
                    Zi[qc + DOF, b] += dt * Zi[qc, b]
        # + Q + P'W - GA'P over full rows, which vectorize: the whole matrix costs less than its
        # upper triangle alone (a coupled two-arm step 12.7 -> 8.0 us, tools/bench_kernels.py;
        # mirrored below)
        for a in range(n):
            for b in range(n):
                Zi[a, b] += Q[i, a, b]
        for c in range(nm):
            for a in range(n):
                pa, ga = sol[c, a], GA[i, c, a]
                for b in range(n):
                    Zi[a, b] += pa * W[c, b] - ga * sol[c, b]
        # control cost terms: sum_j P_j'R_ij P_j and P_j'(R_ij alpha_j - r_ij)
        for j in range(N):
            if j != i and not cross:
                continue
            c0 = DOF * j
            for a in range(DOF):
                for b in range(n + 1):
                    s = 0.0
                    for k in range(DOF):
                        s += R[i, j, a, k] * sol[c0 + k, b]
                    RPa[a, b] = s
                RPa[a, n] -= r[i, j, a]
            for k in range(DOF):
                for a in range(n):
                    pa = sol[c0 + k, a]
                    for b in range(n):
                        Zi[a, b] += pa * RPa[k, b]
                    zeta[i, a] += pa * RPa[k, n]
        # Z is symmetric; its rounding is not, and the game's recursion can grow an asymmetric
        # part backward in time over long horizons (test_recursion_over_a_long_horizon_stays_
        # the_dense_one): keep the upper triangle, mirrored
        for a in range(n):
            for b in range(a):
                Zi[a, b] = Zi[b, a]
    return True


@kernel()
def step_work(n_players: int) -> int:
    """The scratch ``_riccati_step`` needs for ``n_players`` (floats)."""
    nm, n = DOF * n_players, 2 * DOF * n_players
    return n_players * (2 * nm * n + nm * nm + nm) + nm * nm + nm * (n + 1) + nm * n + nm + DOF * (n + 1)


@kernel("(f8, f8[:, :, :, ::1], f8[:, :, ::1], f8[:, :, :, :, ::1], f8[:, :, :, ::1], b1, b1[:, :, ::1],"
        " f8[:, :, ::1], f8[:, ::1], f8[:, :, ::1], f8[:, ::1])", fastmath=True)
def double_integrator_riccati(dt: float, Q: np.ndarray, l: np.ndarray, R: np.ndarray,
                              r: np.ndarray, cross: bool, coupled: np.ndarray, P_out: np.ndarray,
                              a_out: np.ndarray, Z: np.ndarray, zeta: np.ndarray) -> bool:
    """Feedback Nash strategies of the N-arm double-integrator LQ game.

    Q (T+1, N, n, n), l (T+1, N, n); R (T, N, N, 6, 6), r (T, N, N, 6) in the general form
    (``cross`` False: only R[t, i, i] / r[t, i, i] are read); ``coupled`` (T+1, N, N): which
    arms the players' costs couple at each step (with ``cross``, R / r couple them too and must
    be marked; all True: no structure assumed). Outputs P_out (T, 6N, n), a_out (T, 6N) and the
    value functions at t = 0 in Z (N, n, n), zeta (N, n). Returns False if a step's
    first-order conditions are singular.

    Backward from the horizon, the arms coupled at some later step form groups; a group's
    players' value functions and strategies involve only the group's arms (their Z and P
    entries elsewhere stay zero), so each step solves one small game per group, gathered into
    contiguous scratch (``_riccati_step``): with arms rarely in contact, N one-arm games at
    most steps.
    """
    T, N, n = P_out.shape[0], Q.shape[1], Q.shape[2]
    for i in range(N):
        for a in range(n):
            zeta[i, a] = l[T, i, a]
            for b in range(n):
                Z[i, a, b] = Q[T, i, a, b]
    for t in range(T):
        for c in range(DOF * N):
            a_out[t, c] = 0.0
            for b in range(n):
                P_out[t, c, b] = 0.0
    group = np.arange(N)  # each arm's group: its lowest arm (groups only merge going backward)
    members = np.empty(N, np.int64)
    sidx = np.empty(n, np.int64)  # the group's state indices in the cell's state
    cidx = np.empty(DOF * N, np.int64)  # and its control indices
    work = np.empty(step_work(N))
    buffers = np.empty(N * (2 * n * n + 2 * n) + N * N * DOF * (DOF + 1) + DOF * N * (n + 1))
    for t in range(T, -1, -1):
        for a in range(N):  # merge the groups of arms coupled at t
            for b in range(a + 1, N):
                if coupled[t, a, b] and group[a] != group[b]:
                    old, new = max(group[a], group[b]), min(group[a], group[b])
                    for k in range(N):
                        if group[k] == old:
                            group[k] = new
        if t == T:
            continue
        for lead in range(N):
            if group[lead] != lead:
                continue
            k = 0
            for a in range(N):
                if group[a] == lead:
                    members[k] = a
                    k += 1
            if k == N:  # one game of every arm: no gathering
                if not _riccati_step(dt, Q[t], l[t], R[t], r[t], cross, Z, zeta, P_out[t], a_out[t],
                                     work):
                    return False
                continue
            nc, mc = 2 * DOF * k, DOF * k
            for x in range(nc):
                sidx[x] = 2 * DOF * members[x // (2 * DOF)] + x % (2 * DOF)
            for c in range(mc):
                cidx[c] = DOF * members[c // DOF] + c % DOF
            o = 0  # the group's game, gathered into contiguous views of ``buffers``
            Zc = buffers[o:o + k * nc * nc].reshape((k, nc, nc))
            o += k * nc * nc
            Qc = buffers[o:o + k * nc * nc].reshape((k, nc, nc))
            o += k * nc * nc
            zc = buffers[o:o + k * nc].reshape((k, nc))
            o += k * nc
            lc = buffers[o:o + k * nc].reshape((k, nc))
            o += k * nc
            Rc = buffers[o:o + k * k * DOF * DOF].reshape((k, k, DOF, DOF))
            o += k * k * DOF * DOF
            rc = buffers[o:o + k * k * DOF].reshape((k, k, DOF))
            o += k * k * DOF
            Pc = buffers[o:o + mc * nc].reshape((mc, nc))
            o += mc * nc
            ac = buffers[o:o + mc]
            for i in range(k):
                pi = members[i]
                for x in range(nc):
                    sx = sidx[x]
                    zc[i, x] = zeta[pi, sx]
                    lc[i, x] = l[t, pi, sx]
                    for y in range(nc):
                        Zc[i, x, y] = Z[pi, sx, sidx[y]]
                        Qc[i, x, y] = Q[t, pi, sx, sidx[y]]
                for j in range(k):
                    for a in range(DOF):
                        rc[i, j, a] = r[t, pi, members[j], a]
                        for b in range(DOF):
                            Rc[i, j, a, b] = R[t, pi, members[j], a, b]
            if not _riccati_step(dt, Qc, lc, Rc, rc, cross, Zc, zc, Pc, ac, work):
                return False
            for i in range(k):
                pi = members[i]
                for x in range(nc):
                    sx = sidx[x]
                    zeta[pi, sx] = zc[i, x]
                    for y in range(nc):
                        Z[pi, sx, sidx[y]] = Zc[i, x, y]
            for c in range(mc):
                row = cidx[c]
                a_out[t, row] = ac[c]
                for x in range(nc):
                    P_out[t, row, sidx[x]] = Pc[c, x]
    return True


@kernel("(f8, f8[:, :, ::1], f8[:, ::1], f8[:, ::1], f8[:, ::1], f8, f8[:, ::1], f8[:, ::1])",
        fastmath=True)
def double_integrator_rollout(dt: float, P: np.ndarray, alpha: np.ndarray, X: np.ndarray,
                              U: np.ndarray, eta: float, Xn: np.ndarray, Un: np.ndarray) -> None:
    """Roll out u = U - P (x - X) - eta alpha on the true dynamics into Xn (T+1, n), Un (T, 6N)."""
    T, nm = U.shape
    n = X.shape[1]
    h = 0.5 * dt * dt
    dx = np.empty(n)
    for b in range(n):  # Xn[0] = X[0], elementwise (see double_integrator_riccati)
        Xn[0, b] = X[0, b]
    for t in range(T):
        for b in range(n):
            dx[b] = Xn[t, b] - X[t, b]
        for c in range(nm):
            s = U[t, c] - eta * alpha[t, c]
            for b in range(n):
                s -= P[t, c, b] * dx[b]
            Un[t, c] = s
        for c in range(nm):
            qc = c + DOF * (c // DOF)
            u = Un[t, c]
            Xn[t + 1, qc] = Xn[t, qc] + dt * Xn[t, qc + DOF] + h * u
            Xn[t + 1, qc + DOF] = Xn[t, qc + DOF] + dt * u


@kernel("(f8[:, :, :, ::1], f8[:, :, ::1], i8[::1], f8[::1], i8[::1], f8[:, ::1], i8[::1], f8[:, ::1],"
        " f8[::1], f8[::1], b1)", fastmath=True)
def add_pair_penalties(Q: np.ndarray, l: np.ndarray, knot: np.ndarray, tau: np.ndarray,
                       arm_a: np.ndarray, grad_a: np.ndarray, arm_b: np.ndarray,
                       grad_b: np.ndarray, coef: np.ndarray, weight: np.ndarray,
                       inter: bool) -> None:
    """Add the derivatives of active pair penalties 1/2 w max(0, d_s - d)^2 to the players'
    quadratic costs Q (T+1, N, n, n), l (T+1, N, n).

    Entry e sits tau[e] after knot[e]; its distance's gradient w.r.t. arm_a[e]'s joints is
    grad_a[e] (6,) and, for ``inter`` entries, w.r.t. arm_b[e]'s is grad_b[e]. A joint
    gradient g lifts to the knot's state as [g, tau g] (the sample is at q + tau qd).
    coef[e] = -w (d_s - d) is the gradient's factor, weight[e] = w the Gauss-Newton Hessian's.
    Own entries (self, environment) are paid by arm_a's player, inter-arm entries by both.
    """
    idx = np.empty(4 * DOF, np.int64)
    val = np.empty(4 * DOF)
    for e in range(knot.shape[0]):
        t, ts = knot[e], tau[e]
        sides = 2 if inter else 1
        for side in range(sides):
            arm = arm_a[e] if side == 0 else arm_b[e]
            base = 2 * DOF * arm
            for j in range(DOF):
                g = grad_a[e, j] if side == 0 else grad_b[e, j]
                o = 2 * DOF * side + j
                idx[o], val[o] = base + j, g
                idx[o + DOF], val[o + DOF] = base + DOF + j, ts * g
        size = 2 * DOF * sides
        c, w = coef[e], weight[e]
        for p in range(sides):
            player = arm_a[e] if p == 0 else arm_b[e]
            for x in range(size):
                l[t, player, idx[x]] += c * val[x]
                wx = w * val[x]
                for y in range(size):
                    Q[t, player, idx[x], idx[y]] += wx * val[y]


@kernel("(f8[:, :, :], f8[:, :, :], f8[:, :, ::1], f8[:, ::1], f8, f8[::1], f8[::1], f8[::1], f8[:, ::1],"
        " f8, f8, f8, f8, f8, f8, f8, b1, b1, f8[:, ::1], f8[:, :, :, ::1], f8[:, :, ::1],"
        " f8[:, :, :, ::1], f8[:, :, ::1])", fastmath=True)
def add_joint_terms(q: np.ndarray, qd: np.ndarray, u: np.ndarray, goal: np.ndarray, dt: float,
                    v_lim: np.ndarray, q_lo: np.ndarray, q_hi: np.ndarray, a_lim: np.ndarray,
                    w_velocity: float, w_position: float, w_acceleration: float,
                    w_control: float, huber_delta: float, goal_w: float, rest_w: float,
                    running_goal: bool, derivatives: bool, values: np.ndarray, Q: np.ndarray,
                    l: np.ndarray, R: np.ndarray, r: np.ndarray) -> None:
    """The terms of every player's cost that depend on its own joints only.

    q, qd (T+1, N, 6); u (T, N, 6); a_lim (T, 6). Per arm i into values[:, i]: [limits, goal,
    rest, control] -- hinge-squared velocity / position limit penalties at every knot (times
    dt), the goal term (terminal, or at every knot but the last with ``running_goal``), the
    terminal rest term, and the control cost (quadratic, or pseudo-Huber with
    ``huber_delta`` > 0) plus the acceleration-limit hinge. With ``derivatives``, adds their
    gradients and (diagonal) Hessians to Q, l (T+1, N, n, n) / (T+1, N, n) and writes the
    control ones into R (T, N, 6, 6), r (T, N, 6). See costs.py for the terms.
    """
    T1, N = q.shape[0], q.shape[1]
    T = T1 - 1
    values[:] = 0.0
    for i in range(N):
        sq, sv = 2 * DOF * i, 2 * DOF * i + DOF
        for t in range(T1):
            for j in range(DOF):
                v = qd[t, i, j]
                ov = abs(v) - v_lim[j]
                if ov > 0.0:
                    values[0, i] += 0.5 * dt * w_velocity * ov * ov
                    if derivatives:
                        l[t, i, sv + j] += dt * w_velocity * ov * (1.0 if v > 0 else -1.0)
                        Q[t, i, sv + j, sv + j] += dt * w_velocity
                hi, lo = q[t, i, j] - q_hi[j], q_lo[j] - q[t, i, j]
                if hi > 0.0 or lo > 0.0:
                    over = hi if hi > 0.0 else -lo  # signed: the gradient's direction
                    values[0, i] += 0.5 * dt * w_position * over * over
                    if derivatives:
                        l[t, i, sq + j] += dt * w_position * over
                        Q[t, i, sq + j, sq + j] += dt * w_position
                err = q[t, i, j] - goal[i, j]
                if running_goal and t < T:
                    values[1, i] += 0.5 * dt * goal_w * err * err
                    if derivatives:
                        l[t, i, sq + j] += dt * goal_w * err
                        Q[t, i, sq + j, sq + j] += dt * goal_w
                elif not running_goal and t == T:
                    values[1, i] += 0.5 * goal_w * err * err
                    if derivatives:
                        l[t, i, sq + j] += goal_w * err
                        Q[t, i, sq + j, sq + j] += goal_w
                if t == T:
                    values[2, i] += 0.5 * rest_w * v * v
                    if derivatives:
                        l[t, i, sv + j] += rest_w * v
                        Q[t, i, sv + j, sv + j] += rest_w
        for t in range(T):
            for j in range(DOF):
                a = u[t, i, j]
                if huber_delta > 0.0:
                    root = np.sqrt(1.0 + (a / huber_delta) ** 2)
                    values[3, i] += dt * w_control * huber_delta * huber_delta * (root - 1.0)
                    grad, hess = dt * w_control * a / root, dt * w_control / root ** 3
                else:
                    values[3, i] += 0.5 * dt * w_control * a * a
                    grad, hess = dt * w_control * a, dt * w_control
                oa = abs(a) - a_lim[t, j]
                if oa > 0.0:
                    values[3, i] += 0.5 * dt * w_acceleration * oa * oa
                    grad += dt * w_acceleration * oa * (1.0 if a > 0 else -1.0)
                    hess += dt * w_acceleration
                if derivatives:
                    r[t, i, j] = grad
                    for k in range(DOF):
                        R[t, i, j, k] = 0.0
                    R[t, i, j, j] = hess
