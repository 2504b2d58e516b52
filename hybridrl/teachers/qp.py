"""The two-timescale MPC's outer QP in sparse, stage-ordered form (paper, "Two-timescale MPC").

Decision vector, ordered stage by stage (H = horizon, n_x = 4N, n_u = 2N):

    w = [du_0, dx_1, du_1, dx_2, ..., du_{H-1}, dx_H]                     [H (n_u + n_x)]

in deviation coordinates about the reference equilibrium (dx = x_slow - x_slow*, du = u - u_ff).
The problem is

    min  sum_{k=0}^{H-1} du_k' R du_k  +  sum_{k=1}^{H-1} dx_k' Q dx_k  +  dx_H' Q_f dx_H     (x 1/2)
    s.t. dx_1 - Bd du_0               = Ad dx_0          (the measured state enters b only)
         dx_{k+1} - Ad dx_k - Bd du_k = 0                 k = 1 .. H-1
         u_lo <= du_k <= u_hi,  x_lo <= dx_{k+1} <= x_hi  k = 0 .. H-1      (variable boxes)

Every constraint the MPC needs is a box on one variable: torque and pressure boxes on du, the
length box and the exact adjacent-bellows constraint |theta_pitch| <= touching angle - margin on
dx.  So the QP has no general inequality rows, only the dynamics equalities, and its KKT matrix is
block tridiagonal in the stage order above, which PIQP's ``sparse_multistage`` KKT backend
exploits.  Between solves only b (through dx_0) and the variable bounds change; they are written
into preallocated arrays and handed to the solver's own ``update()``; with a moving reference the
linear term c = -Q r_k of a state reference trajectory r_k changes too.

The initial deviation dx_0 is not a decision variable, so its (possibly violated) boxes never make
the problem infeasible; the boxes hold on every *predicted* state dx_1 .. dx_H.

Scaling: the pressure inputs are carried in kPa inside the QP (the columns of Bd and the rows of
R are rescaled accordingly, the cost is unchanged); callers pass and receive SI values.

Two backends solve the same problem:

* ``"piqp"`` (cached): one ``piqp.SparseSolver`` set up once per linearization; each call is
  ``update(b=..., x_l=..., x_u=...)`` + ``solve()``.
* ``"qpsolvers"`` (rebuilt): the sparse matrices are assembled and ``qpsolvers.solve_qp`` is
  called from scratch every time (setup included), with any installed solver.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

BACKENDS = ("piqp", "qpsolvers")
_PIQP_SOLVED = None  # piqp.PIQP_SOLVED, bound on first use (piqp is imported lazily)


@dataclass
class QPSolution:
    """One outer solve.  ``ok`` is False on any non-solved status or non-finite output.

    du: [H, n_u], dx: [H, n_x] (predicted dx_1 .. dx_H), both in SI units (pressure in Pa).
    ``t_total`` is the wall time of ``StageQP.solve`` (s) and ``t_cpu`` the CPU time this thread
    spent in it (insensitive to preemption on a loaded machine); ``t_update``/``t_solve``/
    ``t_setup`` split it where the backend reports them (PIQP's internal timers).
    """

    ok: bool
    status: str
    du: np.ndarray
    dx: np.ndarray
    iterations: int = -1
    t_total: float = math.nan
    t_cpu: float = math.nan
    t_setup: float = math.nan
    t_update: float = math.nan
    t_solve: float = math.nan
    extra: dict = field(default_factory=dict)


def terminal_weight(Ad: np.ndarray, Bd: np.ndarray, Q: np.ndarray, R: np.ndarray, kind: str):
    """Q_f for ``kind`` = "dare" (the discrete algebraic Riccati solution) or "Q" (the stage Q).

    "dare" falls back to Q when the DARE has no stabilizing solution (reported in the returned
    flag).  -> (Q_f [n_x, n_x], used_kind str).
    """
    if kind == "Q":
        return Q.copy(), "Q"
    if kind != "dare":
        raise ValueError(f"terminal={kind!r}; allowed: 'dare', 'Q'")
    try:
        Pf = sla.solve_discrete_are(Ad, Bd, Q, R)
    except (np.linalg.LinAlgError, ValueError):
        return Q.copy(), "Q (DARE failed)"
    if not np.all(np.isfinite(Pf)):
        return Q.copy(), "Q (DARE failed)"
    return 0.5 * (Pf + Pf.T), "dare"


class StageQP:
    """The sparse multistage QP of this module for fixed (Ad, Bd, Q, R, Q_f).

    Ad: [n_x, n_x], Bd: [n_x, n_u] (SI), Q: [n_x, n_x], R: [n_u, n_u] (SI), Q_f: [n_x, n_x].
    ``p_scale`` [n_u]: the internal scale of each input (1e3 on pressure inputs -> kPa).
    """

    def __init__(self, Ad, Bd, Q, R, Qf, horizon: int, p_scale, backend: str = "piqp",
                 qp_solver: str = "piqp", num_threads: int = 1, kkt_solver: str = "sparse_multistage",
                 eps: float | None = None, solver_settings: dict | None = None):
        if backend not in BACKENDS:
            raise ValueError(f"backend={backend!r}; allowed: {BACKENDS}")
        if not (isinstance(horizon, int) and horizon >= 1):
            raise ValueError(f"horizon={horizon!r} must be a positive integer")
        self.backend, self.qp_solver, self.H = backend, qp_solver, horizon
        self.nx, self.nu = Ad.shape[0], Bd.shape[1]
        self.s = np.asarray(p_scale, dtype=float)
        S = np.diag(self.s)
        self.Ad = np.ascontiguousarray(Ad, dtype=float)
        self.Bd_s = np.asarray(Bd, dtype=float) @ S            # du_scaled = du / s
        self.R_s = S @ np.asarray(R, dtype=float) @ S
        self.Q, self.Qf = np.asarray(Q, dtype=float), np.asarray(Qf, dtype=float)
        self.num_threads, self.kkt_solver = int(num_threads), kkt_solver
        self.eps = None if eps is None else float(eps)  # None: the solver's default tolerances
        self.solver_settings = dict(solver_settings or {})  # extra PIQP settings, both backends
        H, nx, nu = self.H, self.nx, self.nu
        self.nz = H * (nx + nu)
        self.neq = H * nx
        self.P, self.A = self._matrices()
        self.c = np.zeros(self.nz)
        self._c_st = self.c.reshape(H, nu + nx)
        self._c_nonzero = self._c_changed = False
        self.b = np.zeros(self.neq)
        self.x_l = np.full(self.nz, -np.inf)
        self.x_u = np.full(self.nz, np.inf)
        # views of the bounds per stage: [H, nu + nx]
        self._xl_st = self.x_l.reshape(H, nu + nx)
        self._xu_st = self.x_u.reshape(H, nu + nx)
        self.bounds_hook = None  # test hook: f(x_l, x_u) -> None, edits the arrays in place
        self._solver = None
        self.n_setups = 0

    # ------------------------------------------------------------------------------------------
    def _matrices(self):
        """Assemble P [nz, nz] and the dynamics equalities A [neq, nz] (CSC, stage order)."""
        H, nx, nu = self.H, self.nx, self.nu
        blocks = []
        for k in range(H):
            blocks += [self.R_s, self.Qf if k == H - 1 else self.Q]
        P = sp.block_diag(blocks, format="csc")
        rows, cols, vals = [], [], []
        eye_r, eye_c = np.arange(nx), np.arange(nx)
        Bi, Bj = np.meshgrid(np.arange(nx), np.arange(nu), indexing="ij")
        Ai, Aj = np.meshgrid(np.arange(nx), np.arange(nx), indexing="ij")
        for k in range(H):
            r0, cu = k * nx, k * (nx + nu)
            cx = cu + nu
            rows += [r0 + Bi.ravel(), r0 + eye_r]
            cols += [cu + Bj.ravel(), cx + eye_c]
            vals += [-self.Bd_s.ravel(), np.ones(nx)]
            if k > 0:
                cprev = cx - (nx + nu)
                rows.append(r0 + Ai.ravel())
                cols.append(cprev + Aj.ravel())
                vals.append(-self.Ad.ravel())
        A = sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                          shape=(self.neq, self.nz))
        return P, A

    def set_data(self, dx0, u_lo, u_hi, x_lo, x_hi, x_ref=None):
        """Write the parts that change: b from dx0 [n_x], stage-invariant boxes (SI units), and
        the linear term from a state reference trajectory.

        u_lo, u_hi: [n_u]; x_lo, x_hi: [n_x] (+-inf for no bound); x_ref: [H, n_x] reference for
        dx_1 .. dx_H (None: zero), entering the cost as (dx_k - r_k)' Q (dx_k - r_k), i.e. the
        linear term c = -Q r_k (-Q_f r_H on the last stage).
        """
        self.b[: self.nx] = self.Ad @ np.asarray(dx0, dtype=float)
        if x_ref is None:
            self._c_changed = self._c_nonzero
            if self._c_nonzero:
                self.c[:] = 0.0
                self._c_nonzero = False
        else:
            r = np.asarray(x_ref, dtype=float)
            cx = self._c_st[:, self.nu:]
            cx[:-1] = -(r[:-1] @ self.Q)  # Q symmetric
            cx[-1] = -(self.Qf @ r[-1])
            self._c_nonzero = self._c_changed = True
        self._xl_st[:, : self.nu] = np.asarray(u_lo, dtype=float) / self.s
        self._xu_st[:, : self.nu] = np.asarray(u_hi, dtype=float) / self.s
        self._xl_st[:, self.nu:] = x_lo
        self._xu_st[:, self.nu:] = x_hi
        if self.bounds_hook is not None:
            self.bounds_hook(self.x_l, self.x_u)

    # ------------------------------------------------------------------------------------------
    def _new_piqp(self):
        global _PIQP_SOLVED
        import piqp

        _PIQP_SOLVED = piqp.PIQP_SOLVED

        s = piqp.SparseSolver()
        s.settings.kkt_solver = getattr(piqp.KKTSolver, self.kkt_solver)
        s.settings.num_threads = self.num_threads
        s.settings.compute_timings = True
        if self.eps is not None:
            s.settings.eps_abs = self.eps
        for k, v in self.solver_settings.items():
            if not hasattr(s.settings, k):
                raise ValueError(f"unknown PIQP setting {k!r}")
            setattr(s.settings, k, v)
        s.settings.verbose = False
        return s

    def solve(self, dx0, u_lo, u_hi, x_lo, x_hi, x_ref=None) -> QPSolution:
        """Solve with the configured backend for the given initial deviation, boxes and
        (optional) state reference trajectory x_ref [H, n_x]."""
        t0, c0 = time.perf_counter(), time.thread_time()
        self.set_data(dx0, u_lo, u_hi, x_lo, x_hi, x_ref)
        if self.backend == "piqp":
            sol = self._solve_piqp()
        else:
            sol = self._solve_qpsolvers()
        sol.t_total = time.perf_counter() - t0
        sol.t_cpu = time.thread_time() - c0
        return sol

    def _unpack(self, w):
        W = w.reshape(self.H, self.nu + self.nx)
        return W[:, : self.nu] * self.s, W[:, self.nu:].copy()

    def _fail(self, status: str, **kw) -> QPSolution:
        return QPSolution(False, status, np.full((self.H, self.nu), np.nan),
                          np.full((self.H, self.nx), np.nan), **kw)

    def _solve_piqp(self) -> QPSolution:
        if self.bounds_hook is not None and np.any(self.x_l > self.x_u):
            # PIQP rejects inverted bounds as invalid data; this is an infeasible QP.  (Callers'
            # own boxes are ordered by construction; only the test hook can invert them.)
            return self._fail("infeasible (inverted bounds)")
        if self._solver is None:
            self._solver = self._new_piqp()
            self._solver.setup(self.P, self.c, self.A, self.b, None, None, None, self.x_l, self.x_u)
            self.n_setups += 1
        elif self._c_changed:
            self._solver.update(c=self.c, b=self.b, x_l=self.x_l, x_u=self.x_u)
        else:
            self._solver.update(b=self.b, x_l=self.x_l, x_u=self.x_u)
        status = self._solver.solve()
        res = self._solver.result
        info = res.info
        kw = dict(iterations=info.iter, t_setup=info.setup_time, t_update=info.update_time,
                  t_solve=info.solve_time)
        if status != _PIQP_SOLVED:
            return self._fail(str(status), **kw)
        w = res.x
        if not np.isfinite(w).all():
            return self._fail("non-finite solution", **kw)
        du, dx = self._unpack(w)
        return QPSolution(True, "solved", du, dx, **kw)

    def _solve_qpsolvers(self) -> QPSolution:
        import qpsolvers

        if np.any(self.x_l > self.x_u):
            return self._fail("infeasible (inverted bounds)")
        P, A = self._matrices()  # rebuilt every call: this path measures the uncached cost
        kwargs = {}
        if self.qp_solver == "piqp":
            import piqp

            kwargs = dict(backend="sparse", kkt_solver=getattr(piqp.KKTSolver, self.kkt_solver),
                          num_threads=self.num_threads)
            if self.eps is not None:
                kwargs["eps_abs"] = self.eps
            kwargs.update(self.solver_settings)
        problem = qpsolvers.Problem(P, self.c.copy(), None, None, A, self.b.copy(),
                                    self.x_l.copy(), self.x_u.copy())
        res = qpsolvers.solve_problem(problem, solver=self.qp_solver, **kwargs)
        if not res.found or res.x is None:
            return self._fail("not found")
        w = np.asarray(res.x)
        if not np.all(np.isfinite(w)):
            return self._fail("non-finite solution")
        du, dx = self._unpack(w)
        return QPSolution(True, "found", du, dx)
