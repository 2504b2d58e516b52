"""The two-timescale MPC's outer QP in sparse, stage-ordered form (paper, "Two-timescale MPC").

Decision vector, ordered stage by stage (H = horizon, n_x = 4N, n_u = 2N, n_s = number of
softened state components, 0 for the hard problem):

    w = [du_0, dx_1, s_1, du_1, dx_2, s_2, ..., du_{H-1}, dx_H, s_H]          [H (n_u + n_x + n_s)]

in deviation coordinates about the reference equilibrium (dx = x_slow - x_slow*, du = u - u_ff).
The problem is

    min  sum_{k=0}^{H-1} du_k' R du_k  +  sum_{k=1}^{H-1} dx_k' Q dx_k  +  dx_H' Q_f dx_H     (x 1/2)
         + sum_{k=1}^{H} [ rho' s_k + 1/2 s_k' diag(mu) s_k ]                    (soft state boxes)
    s.t. dx_1 - Bd du_0               = Ad dx_0          (the measured state enters b only)
         dx_{k+1} - Ad dx_k - Bd du_k = 0                 k = 1 .. H-1
         u_lo <= du_k <= u_hi                             k = 0 .. H-1   (hard input boxes)
         x_lo <= dx_k <= x_hi   on the hard state components (variable boxes)
         dx_k[j] - s_k[j] <= x_hi[j],  -dx_k[j] - s_k[j] <= -x_lo[j],  s_k >= 0
                                on the softened components j = ``soft_idx`` (G rows)

Soft state constraints (exact penalty).  The softened components' boxes are inequality rows
G w <= h, two per component and stage, each touching only that stage's dx_k and its own slack
s_k[j] >= 0 (a variable box), ordered stage by stage after nothing else: the rows of stage k
only involve the variables of block k, so the KKT matrix stays block tridiagonal in the stage
order and PIQP's ``sparse_multistage`` backend still applies.  One slack serves both sides of a
box (they cannot both be violated).  The penalty is exact: if rho[j] exceeds the absolute value
of every Lagrange multiplier of the hard problem's box on component j, the soft problem's
minimizer is the hard one whenever the hard problem is feasible (the quadratic term mu has zero
slope at s = 0 and does not change this); when the hard problem is infeasible the soft one still
has a solution, minimizing the (weighted) violation.  The caller chooses rho and mu
(``teachers.mpc`` documents its choice); ``QPSolution.slack`` [H, n_s] returns the slacks.

Every other constraint is a box on one variable: torque and pressure boxes on du, the
hard state components' boxes on dx (none with the MPC's defaults: velocities are unbounded and
every bounded component is softened).  Between solves only b (through dx_0), the variable
bounds and h change; they are written into preallocated arrays and handed to the solver's own
``update()``; with a moving reference the linear term c = -Q r_k of a state reference trajectory
r_k changes too (the slacks' part rho of c is constant).

The initial deviation dx_0 is not a decision variable, so its (possibly violated) boxes never make
the problem infeasible; the boxes hold on every *predicted* state dx_1 .. dx_H.

Scaling: the pressure inputs are carried in kPa inside the QP (the columns of Bd and the rows of
R are rescaled accordingly, the cost is unchanged); callers pass and receive SI values.

Two backends solve the same problem:

* ``"piqp"`` (cached): one ``piqp.SparseSolver`` set up once per linearization; each call is
  ``update(b=..., h_u=..., x_l=..., x_u=...)`` + ``solve()``.
* ``"qpsolvers"`` (rebuilt): the sparse matrices (P, A and G) are assembled and
  ``qpsolvers.solve_problem`` is called from scratch every time (setup included), with any
  installed solver, on the same problem (G w <= h is one-sided in both).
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

    du: [H, n_u], dx: [H, n_x] (predicted dx_1 .. dx_H), both in SI units (pressure in Pa);
    slack: [H, n_s] the soft state boxes' slacks s_1 .. s_H (the predicted box violation of each
    softened component, in its state's units; n_s = 0 for the hard problem).
    ``t_total`` is the wall time of ``StageQP.solve`` (s) and ``t_cpu`` the CPU time this thread
    spent in it (insensitive to preemption on a loaded machine); ``t_update``/``t_solve``/
    ``t_setup`` split it where the backend reports them (PIQP's internal timers).
    """

    ok: bool
    status: str
    du: np.ndarray
    dx: np.ndarray
    slack: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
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
    ``soft_idx`` [n_s]: the state components whose boxes are soft (None/empty: all hard), with
    exact-penalty weights ``soft_linear`` rho [n_s] > 0 and ``soft_quadratic`` mu [n_s] >= 0 (per
    unit of the component's violation: rad or m; see the module docstring).
    """

    def __init__(self, Ad, Bd, Q, R, Qf, horizon: int, p_scale, backend: str = "piqp",
                 qp_solver: str = "piqp", num_threads: int = 1, kkt_solver: str = "sparse_multistage",
                 eps: float | None = None, solver_settings: dict | None = None,
                 soft_idx=None, soft_linear=None, soft_quadratic=None):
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
        self.soft_idx = np.asarray([] if soft_idx is None else soft_idx, dtype=np.int64)
        ns = self.ns = int(self.soft_idx.size)
        if ns and (self.soft_idx.min() < 0 or self.soft_idx.max() >= self.nx
                   or np.unique(self.soft_idx).size != ns):
            raise ValueError(f"soft_idx={self.soft_idx.tolist()} must be distinct state indices "
                             f"in [0, {self.nx})")
        self.rho = np.broadcast_to(np.asarray(0.0 if soft_linear is None else soft_linear,
                                              dtype=float), (ns,)).copy()
        self.mu = np.broadcast_to(np.asarray(0.0 if soft_quadratic is None else soft_quadratic,
                                             dtype=float), (ns,)).copy()
        if ns and not (np.all(self.rho > 0) and np.all(self.mu >= 0)):
            raise ValueError(f"soft penalty needs rho > 0 and mu >= 0, got rho={self.rho.tolist()}, "
                             f"mu={self.mu.tolist()}")
        self._hard_idx = np.setdiff1d(np.arange(self.nx), self.soft_idx)
        H, nx, nu = self.H, self.nx, self.nu
        nb = self.nb = nu + nx + ns  # one stage block [du_k, dx_{k+1}, s_{k+1}]
        self.nz = H * nb
        self.neq = H * nx
        self.nin = H * 2 * ns
        self.P, self.A, self.G = self._matrices()
        self.c = np.zeros(self.nz)
        self._c_st = self.c.reshape(H, nb)
        self._c_st[:, nu + nx:] = self.rho  # constant: the slacks' linear penalty
        self._c_nonzero = self._c_changed = False
        self.b = np.zeros(self.neq)
        self.h = np.zeros(self.nin)  # [H, 2, ns] per stage: upper rows x_hi, lower rows -x_lo
        self._h_st = self.h.reshape(H, 2, ns)
        self.x_l = np.full(self.nz, -np.inf)
        self.x_u = np.full(self.nz, np.inf)
        # views of the bounds per stage: [H, nb]
        self._xl_st = self.x_l.reshape(H, nb)
        self._xu_st = self.x_u.reshape(H, nb)
        self._xl_st[:, nu + nx:] = 0.0  # s >= 0
        self.bounds_hook = None  # test hook: f(x_l, x_u) -> None, edits the arrays in place
        self._solver = None
        self.n_setups = 0

    def like(self, **overrides) -> "StageQP":
        """A new StageQP on the same data (matrices, horizon, scaling, soft boxes, settings),
        with constructor arguments replaced by ``overrides`` (e.g. backend="qpsolvers")."""
        S = np.diag(1 / self.s)
        kw = dict(horizon=self.H, p_scale=self.s, backend=self.backend, qp_solver=self.qp_solver,
                  num_threads=self.num_threads, kkt_solver=self.kkt_solver, eps=self.eps,
                  solver_settings=self.solver_settings, soft_idx=self.soft_idx,
                  soft_linear=self.rho, soft_quadratic=self.mu)
        kw.update(overrides)
        return StageQP(self.Ad, self.Bd_s @ S, self.Q, S @ self.R_s @ S, self.Qf, **kw)

    # ------------------------------------------------------------------------------------------
    def _matrices(self):
        """Assemble P [nz, nz], the dynamics equalities A [neq, nz] and the soft-box rows
        G [nin, nz] (None when every box is hard), CSC, stage order."""
        H, nx, nu, ns, nb = self.H, self.nx, self.nu, self.ns, self.nb
        blocks = []
        for k in range(H):
            blocks += [self.R_s, self.Qf if k == H - 1 else self.Q]
            if ns:
                blocks.append(sp.diags(self.mu))
        P = sp.block_diag(blocks, format="csc")
        rows, cols, vals = [], [], []
        eye_r, eye_c = np.arange(nx), np.arange(nx)
        Bi, Bj = np.meshgrid(np.arange(nx), np.arange(nu), indexing="ij")
        Ai, Aj = np.meshgrid(np.arange(nx), np.arange(nx), indexing="ij")
        for k in range(H):
            r0, cu = k * nx, k * nb
            cx = cu + nu
            rows += [r0 + Bi.ravel(), r0 + eye_r]
            cols += [cu + Bj.ravel(), cx + eye_c]
            vals += [-self.Bd_s.ravel(), np.ones(nx)]
            if k > 0:
                cprev = cx - nb
                rows.append(r0 + Ai.ravel())
                cols.append(cprev + Aj.ravel())
                vals.append(-self.Ad.ravel())
        A = sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                          shape=(self.neq, self.nz))
        G = None
        if ns:
            # stage k: rows [2k ns, 2k ns + ns): dx_j - s_j <= x_hi_j; next ns: -dx_j - s_j <= -x_lo_j
            j = np.arange(ns)
            rows, cols, vals = [], [], []
            for k in range(H):
                r0, cx, cs = 2 * k * ns, k * nb + nu, k * nb + nu + nx
                rows += [r0 + j, r0 + j, r0 + ns + j, r0 + ns + j]
                cols += [cx + self.soft_idx, cs + j, cx + self.soft_idx, cs + j]
                vals += [np.ones(ns), -np.ones(ns), -np.ones(ns), -np.ones(ns)]
            G = sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                              shape=(self.nin, self.nz))
        return P, A, G

    def set_data(self, dx0, u_lo, u_hi, x_lo, x_hi, x_ref=None, d_aff=None):
        """Write the parts that change: b from dx0 [n_x], stage-invariant boxes (SI units), and
        the linear term from a state reference trajectory.

        u_lo, u_hi: [n_u]; x_lo, x_hi: [n_x] (+-inf for no bound); x_ref: [H, n_x] reference for
        dx_1 .. dx_H (None: zero), entering the cost as (dx_k - r_k)' Q (dx_k - r_k), i.e. the
        linear term c = -Q r_k (-Q_f r_H on the last stage).  d_aff: [n_x] constant affine term
        of the prediction, dx_{k+1} = Ad dx_k + Bd du_k + d_aff (None: zero).
        """
        self.b[: self.nx] = self.Ad @ np.asarray(dx0, dtype=float)
        if d_aff is not None:
            d = np.asarray(d_aff, dtype=float)
            self.b.reshape(self.H, self.nx)[:] = d
            self.b[: self.nx] += self.Ad @ np.asarray(dx0, dtype=float)
            self._b_aff = True
        elif getattr(self, "_b_aff", False):
            self.b[self.nx:] = 0.0
            self._b_aff = False
        if x_ref is None:
            self._c_changed = self._c_nonzero
            if self._c_nonzero:
                self._c_st[:, self.nu:self.nu + self.nx] = 0.0  # the slacks' rho stays
                self._c_nonzero = False
        else:
            r = np.asarray(x_ref, dtype=float)
            cx = self._c_st[:, self.nu:self.nu + self.nx]
            cx[:-1] = -(r[:-1] @ self.Q)  # Q symmetric
            cx[-1] = -(self.Qf @ r[-1])
            self._c_nonzero = self._c_changed = True
        self._xl_st[:, : self.nu] = np.asarray(u_lo, dtype=float) / self.s
        self._xu_st[:, : self.nu] = np.asarray(u_hi, dtype=float) / self.s
        x_lo = np.broadcast_to(np.asarray(x_lo, dtype=float), (self.nx,))
        x_hi = np.broadcast_to(np.asarray(x_hi, dtype=float), (self.nx,))
        nu, hi = self.nu, self._hard_idx
        self._xl_st[:, nu + hi] = x_lo[hi]
        self._xu_st[:, nu + hi] = x_hi[hi]
        if self.ns:
            self._h_st[:, 0] = x_hi[self.soft_idx]
            self._h_st[:, 1] = -x_lo[self.soft_idx]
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

    def solve(self, dx0, u_lo, u_hi, x_lo, x_hi, x_ref=None, d_aff=None) -> QPSolution:
        """Solve with the configured backend for the given initial deviation, boxes,
        (optional) state reference trajectory x_ref [H, n_x] and affine term d_aff [n_x]."""
        t0, c0 = time.perf_counter(), time.thread_time()
        self.set_data(dx0, u_lo, u_hi, x_lo, x_hi, x_ref, d_aff)
        if self.backend == "piqp":
            sol = self._solve_piqp()
        else:
            sol = self._solve_qpsolvers()
        sol.t_total = time.perf_counter() - t0
        sol.t_cpu = time.thread_time() - c0
        return sol

    def _unpack(self, w):
        """w [nz] -> (du [H, n_u] SI, dx [H, n_x], slack [H, n_s] clipped at 0)."""
        W = w.reshape(self.H, self.nb)
        nu, nx = self.nu, self.nx
        return (W[:, :nu] * self.s, W[:, nu:nu + nx].copy(),
                np.maximum(W[:, nu + nx:], 0.0))

    def _fail(self, status: str, **kw) -> QPSolution:
        return QPSolution(False, status, np.full((self.H, self.nu), np.nan),
                          np.full((self.H, self.nx), np.nan),
                          np.full((self.H, self.ns), np.nan), **kw)

    def _solve_piqp(self) -> QPSolution:
        if self.bounds_hook is not None and np.any(self.x_l > self.x_u):
            # PIQP rejects inverted bounds as invalid data; this is an infeasible QP.  (Callers'
            # own boxes are ordered by construction; only the test hook can invert them.)
            return self._fail("infeasible (inverted bounds)")
        if self._solver is None:
            self._solver = self._new_piqp()
            G, h = (self.G, self.h) if self.ns else (None, None)
            self._solver.setup(self.P, self.c, self.A, self.b, G, None, h, self.x_l, self.x_u)
            self.n_setups += 1
        else:
            kw = dict(b=self.b, x_l=self.x_l, x_u=self.x_u)
            if self._c_changed:
                kw["c"] = self.c
            if self.ns:
                kw["h_u"] = self.h
            self._solver.update(**kw)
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
        du, dx, sl = self._unpack(w)
        return QPSolution(True, "solved", du, dx, sl, **kw)

    def _solve_qpsolvers(self) -> QPSolution:
        import qpsolvers

        if np.any(self.x_l > self.x_u):
            return self._fail("infeasible (inverted bounds)")
        P, A, G = self._matrices()  # rebuilt every call: this path measures the uncached cost
        kwargs = {}
        if self.qp_solver == "piqp":
            import piqp

            kwargs = dict(backend="sparse", kkt_solver=getattr(piqp.KKTSolver, self.kkt_solver),
                          num_threads=self.num_threads)
            if self.eps is not None:
                kwargs["eps_abs"] = self.eps
            kwargs.update(self.solver_settings)
        h = self.h.copy() if self.ns else None
        problem = qpsolvers.Problem(P, self.c.copy(), G, h, A, self.b.copy(),
                                    self.x_l.copy(), self.x_u.copy())
        res = qpsolvers.solve_problem(problem, solver=self.qp_solver, **kwargs)
        if not res.found or res.x is None:
            return self._fail("not found")
        w = np.asarray(res.x)
        if not np.all(np.isfinite(w)):
            return self._fail("non-finite solution")
        du, dx, sl = self._unpack(w)
        return QPSolution(True, "found", du, dx, sl)
