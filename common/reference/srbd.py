"""SRBD trajectory optimisation (paper eqs. 2-3) in CasADi/IPOPT: one fixed command, one prescribed gait.

State x_k = [p_com (3), v_com (3), L_com (3)], controls u_k = [f_L (3), f_R (3), rho (2)] on knots of spacing dt.
Discretisation (zero-order-hold forces): a_k = g + (f_L + f_R)/m; v_{k+1} = v_k + dt a_k;
p_{k+1} = p_k + dt v_k + dt^2/2 a_k; L_{k+1} = L_k + dt sum_i (p^i_k - p_k) x f^i_k  (eq. 2a, 2b).
Footholds follow a Raibert-style schedule along the commanded path (see ``footholds``), so they are data, not
decision variables, and the problem stays small (about 17 N variables).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

# Inscribed 8-face friction pyramid: n_j . f_xy <= mu cos(pi/8) f_z keeps every force inside the exact cone.
PYRAMID_FACES = 8
PYRAMID_NORMALS = np.stack(
    [
        np.cos(np.arange(PYRAMID_FACES) * 2 * np.pi / PYRAMID_FACES + np.pi / PYRAMID_FACES),
        np.sin(np.arange(PYRAMID_FACES) * 2 * np.pi / PYRAMID_FACES + np.pi / PYRAMID_FACES),
    ],
    axis=1,
)  # [8, 2]
PYRAMID_SCALE = float(np.cos(np.pi / PYRAMID_FACES))


@dataclass(frozen=True)
class Gait:
    """Prescribed periodic contact schedule: left stance while phase in [0, duty), right offset by ``offset``."""

    period: float  # s
    duty: float  # stance fraction per foot; < 0.5 gives a flight phase; 1.0 is standing
    offset: float = 0.5  # right-foot phase offset (fraction of the period)

    def contact(self, t: np.ndarray) -> np.ndarray:
        """Binary contact indicators c [T, 2] (L, R) at times t [T]."""
        if self.duty >= 1.0:
            return np.ones((len(t), 2))
        ph_l = np.mod(t / self.period, 1.0)
        ph_r = np.mod(t / self.period - self.offset, 1.0)
        return np.stack([ph_l < self.duty - 1e-9, ph_r < self.duty - 1e-9], axis=1).astype(np.float64)


@dataclass(frozen=True)
class SRBDParams:
    """Model constants and cost weights of the TO (eq. 3) plus the additions documented in docs/dataset.md.

    No defaults: each field is the ``DatasetConfig`` key of the same name (its doc says what it means), and
    ``common.reference.jobs.srbd_params`` builds one from the config, the one source of these values."""

    mass: float  # kg
    gravity: float  # m/s^2
    dt: float  # s, knot spacing
    com_height: float  # m, nominal CoM height h
    mu: float  # friction coefficient of the pyramid
    f_max: float  # N, per foot (F_max of eq. 3)
    stance_width: float  # m, nominal lateral foot separation
    min_stance_width: float  # m, lower bound on lateral separation of consecutive footholds
    swing_height: float  # m, apex of the (dynamically irrelevant) swing-foot path
    q_v: float  # Q_v on (v_xy - v_cmd_xy)^2
    q_L: float  # Q_L on L^2
    r_f: float  # R_f on (f / (m g))^2
    q_z: float  # addition: CoM height (p_z - h)^2, keeps the SRBD from sagging
    q_vz: float  # addition: vertical CoM velocity v_z^2, damps bouncing between double supports
    max_iter: int  # IPOPT iteration limit


@dataclass
class SRBDTrajectory:
    """One solved trajectory on N knots (states at knot k, the force applied over [k, k+1])."""

    t: np.ndarray  # [N]
    p_com: np.ndarray  # [N, 3]
    v_com: np.ndarray  # [N, 3]
    L_com: np.ndarray  # [N, 3]
    p_L: np.ndarray  # [N, 3]
    p_R: np.ndarray  # [N, 3]
    f_L: np.ndarray  # [N, 3]
    f_R: np.ndarray  # [N, 3]
    contact: np.ndarray  # [N, 2]
    yaw: np.ndarray  # [N] integrated commanded heading
    command: np.ndarray  # [3] (v_x, v_y, omega_z), heading frame
    status: str = ""
    success: bool = False
    iterations: int = 0
    solve_time_s: float = 0.0
    cost: float = float("nan")
    extra: dict[str, float] = field(default_factory=dict)

    def slice(self, start: int, stop: int) -> SRBDTrajectory:
        """Knots [start, stop) (used to cut the start transient and the end effect)."""
        s = np.s_[start:stop]
        return SRBDTrajectory(
            t=self.t[s],
            p_com=self.p_com[s],
            v_com=self.v_com[s],
            L_com=self.L_com[s],
            p_L=self.p_L[s],
            p_R=self.p_R[s],
            f_L=self.f_L[s],
            f_R=self.f_R[s],
            contact=self.contact[s],
            yaw=self.yaw[s],
            command=self.command,
            status=self.status,
            success=self.success,
            iterations=self.iterations,
            solve_time_s=self.solve_time_s,
            cost=self.cost,
            extra=dict(self.extra),
        )

    def Ldot(self) -> np.ndarray:
        """Angular momentum rate of eq. (2b) at each knot: sum_i (p^i - p_com) x f^i, [N, 3]."""
        return np.cross(self.p_L - self.p_com, self.f_L) + np.cross(self.p_R - self.p_com, self.f_R)


def nominal_path(command: np.ndarray, t: np.ndarray, com_height: float) -> tuple[np.ndarray, np.ndarray]:
    """Commanded heading yaw(t) = omega t and the path p(t) = int R(yaw) v_cmd_xy; returns p [T, 3], yaw [T]."""
    vx, vy, wz = (float(c) for c in command)
    yaw = wz * t
    if abs(wz) < 1e-9:
        x, y = vx * t, vy * t
    else:  # closed form of int_0^t R(w s) [vx, vy] ds
        x = (vx * np.sin(yaw) + vy * (np.cos(yaw) - 1.0)) / wz
        y = (vx * (1.0 - np.cos(yaw)) + vy * np.sin(yaw)) / wz
    return np.stack([x, y, np.full_like(t, com_height)], axis=1), yaw


def _stance_intervals(c: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) knot ranges where the binary signal c [T] is 1."""
    out, start = [], None
    for k, v in enumerate(c):
        if v > 0.5 and start is None:
            start = k
        elif v <= 0.5 and start is not None:
            out.append((start, k))
            start = None
    if start is not None:
        out.append((start, len(c)))
    return out


def footholds(command: np.ndarray, gait: Gait, t: np.ndarray, params: SRBDParams) -> tuple[np.ndarray, ...]:
    """Raibert-style schedule: each stance's foothold sits under the nominal hip at mid-stance (z = 0).

    Half-width grows with |v_y| T/4 so that consecutive footholds stay at least ``min_stance_width`` apart
    while side-stepping. Swing feet move on a parabola between footholds (they carry no force).
    Returns p_L [T, 3], p_R [T, 3], contact [T, 2].
    """
    dt = params.dt
    contact = gait.contact(t)
    vy = abs(float(command[1]))
    half = max(params.stance_width / 2, params.min_stance_width / 2 + vy * (gait.period / 4 + dt))
    full = gait.duty * gait.period / dt  # nominal stance length in knots
    feet = []
    for side, sign in ((0, 1.0), (1, -1.0)):
        p = np.zeros((len(t), 3))
        intervals = _stance_intervals(contact[:, side])
        holds = []
        for a, b in intervals:
            # a stance cut by the horizon keeps its nominal length, so its foothold matches the periodic gait
            if a == 0 and b < len(t):
                a_true, b_true = b - full, float(b)
            elif b == len(t) and a > 0:
                a_true, b_true = float(a), a + full
            else:
                a_true, b_true = float(a), float(b)
            t_mid = np.array([0.5 * (a_true + b_true - 1) * dt])
            p_mid, yaw_mid = nominal_path(command, t_mid, params.com_height)
            lat = np.array([-np.sin(yaw_mid[0]), np.cos(yaw_mid[0])]) * sign * half
            hold = np.array([p_mid[0, 0] + lat[0], p_mid[0, 1] + lat[1], 0.0])
            holds.append(hold)
            p[a:b] = hold
        for j in range(len(intervals) - 1):  # swing between stance j and j+1
            a, b = intervals[j][1], intervals[j + 1][0]
            s = (np.arange(a, b) - a + 1) / (b - a + 1)
            p[a:b] = holds[j] + (holds[j + 1] - holds[j]) * s[:, None]
            p[a:b, 2] = 4 * params.swing_height * s * (1 - s)
        if intervals:  # before the first / after the last stance: hold the nearest foothold
            p[: intervals[0][0]] = holds[0]
            p[intervals[-1][1] :] = holds[-1]
        feet.append(p)
    return feet[0], feet[1], contact


def _cross(a: Any, b: Any) -> Any:
    """Column-wise cross product of 3 x N CasADi matrices."""
    import casadi as ca

    return ca.vertcat(
        a[1, :] * b[2, :] - a[2, :] * b[1, :],
        a[2, :] * b[0, :] - a[0, :] * b[2, :],
        a[0, :] * b[1, :] - a[1, :] * b[0, :],
    )


_SOLVERS: dict[tuple[int, SRBDParams], Any] = {}


def _build_solver(N: int, params: SRBDParams) -> Any:
    """The NLP of eq. (3) on N knots, with footholds, contact and reference velocity as parameters.

    Built once per (N, params) and process (SX graph, so IPOPT callbacks are cheap); commands reuse it.
    Decision vector w = [X (9 x N), U (6 x N-1, forces / (m g)), Rho (2 x N-1)], column-major.
    """
    import casadi as ca

    m, g, dt = params.mass, params.gravity, params.dt
    mg = m * g
    X = ca.SX.sym("X", 9, N)
    U = ca.SX.sym("U", 6, N - 1)
    Rho = ca.SX.sym("Rho", 2, N - 1)
    PL = ca.SX.sym("pL", 3, N - 1)
    PR = ca.SX.sym("pR", 3, N - 1)
    Vref = ca.SX.sym("vref", 2, N)
    X0 = ca.SX.sym("x0", 9)
    p, v, L = X[0:3, :-1], X[3:6, :-1], X[6:9, :-1]
    fL, fR = mg * U[0:3, :], mg * U[3:6, :]
    a = (fL + fR) / m - ca.repmat(ca.DM([0.0, 0.0, g]), 1, N - 1)  # eq. (2a): m a = m g + sum f
    Ldot = _cross(PL - p, fL) + _cross(PR - p, fR)  # eq. (2b)
    dyn = ca.vertcat(
        X[0:3, 1:] - (p + dt * v + 0.5 * dt**2 * a), X[3:6, 1:] - (v + dt * a), X[6:9, 1:] - (L + dt * Ldot)
    )
    force_cap = ca.vertcat(U[2, :] - params.f_max / mg * Rho[0, :], U[5, :] - params.f_max / mg * Rho[1, :])  # <= 0
    cone = []
    for off in (0, 3):  # inscribed 8-face pyramid: n_j . f_xy - mu cos(pi/8) f_z <= 0
        for n in PYRAMID_NORMALS:
            cone.append(n[0] * U[off, :] + n[1] * U[off + 1, :] - params.mu * PYRAMID_SCALE * U[off + 2, :])
    G = ca.vertcat(ca.vec(dyn), ca.vec(force_cap), ca.vec(ca.vertcat(*cone)), X[:, 0] - X0)
    J = (
        params.q_v * ca.sumsqr(X[3:5, :] - Vref)
        + params.q_L * ca.sumsqr(X[6:9, :])
        + params.q_z * ca.sumsqr(X[2, :] - params.com_height)
        + params.q_vz * ca.sumsqr(X[5, :])
        + params.r_f * ca.sumsqr(U)
    )
    w = ca.vertcat(ca.vec(X), ca.vec(U), ca.vec(Rho))
    P = ca.vertcat(ca.vec(PL), ca.vec(PR), ca.vec(Vref), X0)
    opts: dict[str, Any] = {
        "print_time": False,
        "ipopt": {
            "print_level": 0,
            "sb": "yes",
            "max_iter": params.max_iter,
            "linear_solver": "mumps",
            "tol": 1e-8,
            "constr_viol_tol": 1e-9,
        },
    }
    solver = ca.nlpsol("srbd_to", "ipopt", {"x": w, "p": P, "f": J, "g": G}, opts)
    n_eq = 9 * (N - 1)
    return solver, n_eq, G.shape[0]


def solve_srbd_to(command: np.ndarray, gait: Gait, n_knots: int, params: SRBDParams) -> SRBDTrajectory:
    """Solve eq. (3) for one command on ``n_knots`` knots; never raises on solver failure (see ``success``)."""
    m, g, dt, N = params.mass, params.gravity, params.dt, n_knots
    mg = m * g
    command = np.asarray(command, dtype=np.float64)
    t = np.arange(N) * dt
    p_L, p_R, contact = footholds(command, gait, t, params)
    p_nom, yaw = nominal_path(command, t, params.com_height)
    v_ref = np.stack(
        [np.cos(yaw) * command[0] - np.sin(yaw) * command[1], np.sin(yaw) * command[0] + np.cos(yaw) * command[1]],
        axis=1,
    )  # [N, 2] world frame
    key = (N, params)
    if key not in _SOLVERS:
        _SOLVERS[key] = _build_solver(N, params)
    solver, n_eq, n_g = _SOLVERS[key]

    # bounds: dynamics and initial state equalities, force cap and cone <= 0; f_z >= 0, 0 <= rho <= c (eq. 3)
    lbg = np.full(n_g, -np.inf)
    ubg = np.zeros(n_g)
    lbg[:n_eq] = 0.0
    lbg[-9:] = 0.0
    nx, nu = 9 * N, 6 * (N - 1)
    lbx = np.full(nx + nu + 2 * (N - 1), -np.inf)
    ubx = np.full_like(lbx, np.inf)
    lbU = np.full((6, N - 1), -np.inf)
    lbU[[2, 5]] = 0.0
    lbx[nx : nx + nu] = lbU.T.reshape(-1)
    lbx[nx + nu :] = 0.0
    ubx[nx + nu :] = contact[:-1].reshape(-1)  # column-major vec of Rho [2, N-1]
    x0_state = np.r_[p_nom[0], v_ref[0], 0.0, 0.0, 0.0, 0.0]  # on the path, at the command, no momentum
    par = np.concatenate([p_L[:-1].reshape(-1), p_R[:-1].reshape(-1), v_ref.reshape(-1), x0_state])

    # warm start: nominal path, weight shared by the stance feet
    n_st = np.maximum(contact[:-1].sum(1), 1.0)
    X0 = np.zeros((N, 9))
    X0[:, 0:3] = p_nom
    X0[:, 3:5] = v_ref
    U0 = np.zeros((N - 1, 6))
    U0[:, 2] = contact[:-1, 0] / n_st
    U0[:, 5] = contact[:-1, 1] / n_st
    w0 = np.concatenate([X0.reshape(-1), U0.reshape(-1), contact[:-1].reshape(-1)])

    t0 = time.perf_counter()
    sol = solver(x0=w0, p=par, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
    elapsed = time.perf_counter() - t0
    stats = solver.stats()
    w = np.asarray(sol["x"]).reshape(-1)
    Xv = w[:nx].reshape(N, 9)
    Uv = mg * w[nx : nx + nu].reshape(N - 1, 6)
    Uv = np.concatenate([Uv, Uv[-1:]], axis=0)  # hold the last force on the final knot (cut later)
    return SRBDTrajectory(
        t=t,
        p_com=Xv[:, 0:3].copy(),
        v_com=Xv[:, 3:6].copy(),
        L_com=Xv[:, 6:9].copy(),
        p_L=p_L,
        p_R=p_R,
        f_L=Uv[:, 0:3].copy(),
        f_R=Uv[:, 3:6].copy(),
        contact=contact,
        yaw=yaw,
        command=command,
        status=str(stats.get("return_status", "unknown")),
        success=bool(stats.get("success", False)),
        iterations=int(stats.get("iter_count", -1)),
        solve_time_s=elapsed,
        cost=float(sol["f"]),
    )
