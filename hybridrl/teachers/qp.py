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

Sensitivity (``StageQP.sensitivity``, with ``keep_kkt``).  With the active set of a solution
fixed, the minimizer is an affine function of b (dx_0, d_aff) and of the bounds; its derivative
follows from one sparse LU of the reduced KKT matrix (active bounds fix their variables, active
G rows join the equalities).  The active set is read from the solution's multipliers and checked
on the exact ("polished") minimizer of that active set, which the same factorization gives:
``teachers.sensitivity`` and ``GoalLabeller.label_with_jacobian`` chain it to the MPC's command.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

BACKENDS = ("piqp", "qpsolvers")
# the parts of the primal-dual point kept in QPSolution.kkt (PIQP's result attribute names; x = w)
_KKT_KEYS = ("x", "y", "z_bl", "s_bl", "z_bu", "s_bu", "z_u", "s_u")
KKT_CACHE_SIZE = 8  # reduced-KKT factorizations a caller's cache keeps (about 0.2 MB each at N = 3)
_PIQP_SOLVED = None  # piqp.PIQP_SOLVED, bound on first use (piqp is imported lazily)
_NDARRAY, _F64 = np.ndarray, np.dtype(np.float64)


@dataclass
class QPSolution:
    """One outer solve.  ``ok`` is False on any non-solved status or non-finite output.

    du: [H, n_u], dx: [H, n_x] (predicted dx_1 .. dx_H), both in SI units (pressure in Pa);
    slack: [H, n_s] the soft state boxes' slacks s_1 .. s_H (the predicted box violation of each
    softened component, in its state's units; n_s = 0 for the hard problem).
    ``t_total`` is the wall time of ``StageQP.solve`` (s) and ``t_cpu`` the CPU time this thread
    spent in it (insensitive to preemption on a loaded machine); ``t_update``/``t_solve``/
    ``t_setup`` split it where the backend reports them (PIQP's internal timers).
    ``kkt``: the solver's primal-dual point in the QP's internal variables (pressure in kPa), for
    ``StageQP.active_set`` and ``StageQP.sensitivity``: x [nz] (= w), y [neq] (equalities), and for
    each side of each inequality its multiplier z >= 0 and slack s >= 0 (s = inf where that side
    is unbounded): z_bl, s_bl, z_bu, s_bu [nz] (variable bounds), z_u, s_u [nin] (G rows).
    With them the data the point solves: b [neq], c [nz], h [nin], x_l, x_u [nz] (copies: the
    QP's own arrays are overwritten by its next solve).  Empty on a failed solve and unless the
    StageQP keeps it (``keep_kkt``).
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
    kkt: dict = field(default_factory=dict)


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
    ``keep_kkt``: keep every solution's primal-dual point in ``QPSolution.kkt`` (needed by
    ``sensitivity``).
    """

    def __init__(self, Ad, Bd, Q, R, Qf, horizon: int, p_scale, backend: str = "piqp",
                 qp_solver: str = "piqp", num_threads: int = 1, kkt_solver: str = "sparse_multistage",
                 eps: float | None = None, solver_settings: dict | None = None,
                 soft_idx=None, soft_linear=None, soft_quadratic=None, keep_kkt: bool = False):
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
        self._b_st = self.b.reshape(H, nx)  # b per stage (a view)
        self._b_aff = False  # b[nx:] holds an affine term
        self.h = np.zeros(self.nin)  # [H, 2, ns] per stage: upper rows x_hi, lower rows -x_lo
        self._h_st = self.h.reshape(H, 2, ns)
        self.x_l = np.full(self.nz, -np.inf)
        self.x_u = np.full(self.nz, np.inf)
        # views of the bounds per stage: [H, nb]
        self._xl_st = self.x_l.reshape(H, nb)
        self._xu_st = self.x_u.reshape(H, nb)
        self._xl_st[:, nu + nx:] = 0.0  # s >= 0
        # the stage block's bounds, written once per change of the boxes and broadcast to every
        # stage; the slacks' entries (s >= 0) and the soft components' (+-inf) never change
        self._row_l, self._row_u = self._xl_st[0].copy(), self._xu_st[0].copy()
        self._box_key = None  # the bytes of the last (u_lo, u_hi, x_lo, x_hi), None: rewrite
        self._box_key_len = 8 * 2 * (nu + nx)
        self._bounds_changed = True  # x_l, x_u, h differ from what the solver holds
        self.bounds_hook = None  # test hook: f(x_l, x_u) -> None, edits the arrays in place
        # keep each solution's primal-dual point and data in QPSolution.kkt (for sensitivity();
        # off by default: the copies cost about 12 us a solve, 2-3 % of a hot-path solve)
        self.keep_kkt = bool(keep_kkt)
        self._solver = None
        self.n_setups = 0

    def like(self, **overrides) -> "StageQP":
        """A new StageQP on the same data (matrices, horizon, scaling, soft boxes, settings),
        with constructor arguments replaced by ``overrides`` (e.g. backend="qpsolvers")."""
        S = np.diag(1 / self.s)
        kw = dict(horizon=self.H, p_scale=self.s, backend=self.backend, qp_solver=self.qp_solver,
                  num_threads=self.num_threads, kkt_solver=self.kkt_solver, eps=self.eps,
                  solver_settings=self.solver_settings, soft_idx=self.soft_idx,
                  soft_linear=self.rho, soft_quadratic=self.mu, keep_kkt=self.keep_kkt)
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
        nx, nu = self.nx, self.nu
        b = self.b
        if d_aff is not None:
            self._b_st[:] = d_aff  # every stage: dx_{k+1} - Ad dx_k - Bd du_k = d_aff
            b[:nx] += self.Ad @ dx0
            self._b_aff = True
        else:
            if self._b_aff:
                b[nx:] = 0.0
                self._b_aff = False
            b[:nx] = self.Ad @ dx0
        if x_ref is None:
            self._c_changed = self._c_nonzero
            if self._c_nonzero:
                self._c_st[:, nu:nu + nx] = 0.0  # the slacks' rho stays
                self._c_nonzero = False
        else:
            r = np.asarray(x_ref, dtype=float)
            cx = self._c_st[:, nu:nu + nx]
            cx[:-1] = -(r[:-1] @ self.Q)  # Q symmetric
            cx[-1] = -(self.Qf @ r[-1])
            self._c_nonzero = self._c_changed = True
        # the boxes are stage-invariant and, for a constant reference and feedforward, the same
        # from solve to solve: the bounds (and h) are rewritten, and handed to update(), only
        # when one of the four boxes changed.  The key is the boxes' bytes (float64 arrays of
        # their full sizes; any other input is rewritten every time): one C call instead of
        # four comparisons on the hot path
        key = None
        if (type(u_lo) is _NDARRAY and type(u_hi) is _NDARRAY and type(x_lo) is _NDARRAY
                and type(x_hi) is _NDARRAY and u_lo.dtype is _F64 and u_hi.dtype is _F64
                and x_lo.dtype is _F64 and x_hi.dtype is _F64):
            try:
                key = b"".join((u_lo, u_hi, x_lo, x_hi))
            except (TypeError, BufferError):  # not contiguous
                key = None
            if len(key or b"") != self._box_key_len:
                key = None
        if key is None or key != self._box_key:
            u_lo = np.asarray(u_lo, dtype=float)
            u_hi = np.asarray(u_hi, dtype=float)
            x_lo = np.broadcast_to(np.asarray(x_lo, dtype=float), (nx,))
            x_hi = np.broadcast_to(np.asarray(x_hi, dtype=float), (nx,))
            self._box_key = key  # None: compare false next time
            row_l, row_u = self._row_l, self._row_u  # one stage block [du, dx, s]
            row_l[:nu] = u_lo / self.s
            row_u[:nu] = u_hi / self.s
            hi = self._hard_idx
            row_l[nu + hi] = x_lo[hi]
            row_u[nu + hi] = x_hi[hi]
            self._xl_st[:] = row_l
            self._xu_st[:] = row_u
            if self.ns:
                self._h_st[:, 0] = x_hi[self.soft_idx]
                self._h_st[:, 1] = -x_lo[self.soft_idx]
            self._bounds_changed = True
        if self.bounds_hook is not None:
            self.bounds_hook(self.x_l, self.x_u)
            self._box_key = None  # the hook edits the arrays in place: rewrite them next time
            self._bounds_changed = True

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
            # only what changed: b always (the measured state), the bounds and h when a box
            # moved, c when the reference trajectory did (PIQP keeps the rest, scaled, from the
            # last setup/update; the preconditioner depends only on the matrices)
            if self._bounds_changed:
                if self.ns:
                    self._solver.update(b=self.b, x_l=self.x_l, x_u=self.x_u, h_u=self.h,
                                        c=self.c if self._c_changed else None)
                else:
                    self._solver.update(b=self.b, x_l=self.x_l, x_u=self.x_u,
                                        c=self.c if self._c_changed else None)
            elif self._c_changed:
                self._solver.update(b=self.b, c=self.c)
            else:
                self._solver.update(b=self.b)
        self._bounds_changed = False
        status = self._solver.solve()
        res = self._solver.result
        info = res.info
        if status != _PIQP_SOLVED:
            return self._fail(str(status), iterations=info.iter, t_setup=info.setup_time,
                              t_update=info.update_time, t_solve=info.solve_time)
        w = res.x  # a view of the solver's result (overwritten by its next solve)
        # a NaN or inf anywhere makes the sum non-finite; a finite sum settles it in one call
        if not math.isfinite(w.sum()) and not np.isfinite(w).all():
            return self._fail("non-finite solution", iterations=info.iter,
                              t_setup=info.setup_time, t_update=info.update_time,
                              t_solve=info.solve_time)
        du, dx, sl = self._unpack(w)  # new arrays
        kkt = {}
        if self.keep_kkt:
            kkt = {k: np.array(getattr(res, k), dtype=float) for k in _KKT_KEYS}
            for k in ("s_bl", "s_bu", "s_u"):  # PIQP reports 1e30 as an infinite bound's slack
                kkt[k][kkt[k] >= 1e29] = np.inf
            kkt.update(self._data_copy())
        return QPSolution(True, "solved", du, dx, sl, iterations=info.iter,
                          t_setup=info.setup_time, t_update=info.update_time,
                          t_solve=info.solve_time, kkt=kkt)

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
        kkt = {}
        if self.keep_kkt and res.y is not None and (res.z is not None or not self.ns) \
                and res.z_box is not None:
            # qpsolvers: one signed multiplier per box (negative on the lower side)
            zb = np.asarray(res.z_box, dtype=float)
            kkt = dict(x=w.copy(), y=np.asarray(res.y, dtype=float),
                       z_bl=np.maximum(-zb, 0.0), s_bl=w - self.x_l,
                       z_bu=np.maximum(zb, 0.0), s_bu=self.x_u - w,
                       z_u=np.asarray(res.z if self.ns else np.zeros(0), dtype=float),
                       s_u=h - G @ w if self.ns else np.zeros(0), **self._data_copy())
        return QPSolution(True, "found", du, dx, sl, kkt=kkt)

    def _data_copy(self) -> dict:
        return dict(b=self.b.copy(), c=self.c.copy(), h=self.h.copy(), x_l=self.x_l.copy(),
                    x_u=self.x_u.copy())

    # ------------------------------------------------------------------------------------------
    # sensitivity of the solution: the parametric QP with its active set fixed

    def active_set(self, sol: QPSolution):
        """The inequalities active at a solution as its interior-point multipliers read.

        -> (lower [nz], upper [nz], rows [nin]) bool: variable w_j on its lower / upper bound, G
        row r holding with equality.  An interior-point solution has z s ~ mu > 0 on every
        inequality side; a side counts as active where its multiplier exceeds its slack, z > s,
        both in the QP's internal variables (kPa on the pressure inputs).  Strictly
        complementary sides are far from that threshold (z / s > 1e10 on the MPC's binding
        boxes); ``sensitivity`` checks the reading and corrects it where it is not.
        """
        k = sol.kkt
        if not (sol.ok and k):
            raise ValueError(f"solution {sol.status!r} carries no primal-dual point (a failed "
                             f"solve, or the StageQP had keep_kkt=False)")
        lower = np.isfinite(k["s_bl"]) & (k["z_bl"] > k["s_bl"])
        upper = np.isfinite(k["s_bu"]) & (k["z_bu"] > k["s_bu"])
        upper &= ~lower | (k["z_bu"] > k["z_bl"])  # both only for x_l = x_u: the larger z
        lower &= ~upper
        rows = np.isfinite(k["s_u"]) & (k["z_u"] > k["s_u"])
        return lower, upper, rows

    def _kkt_template(self, cache=None):
        """[[P, A', G'], [A, 0, 0], [G, 0, 0]] (CSR) over (w, y, z), of which every reduced KKT
        matrix is a principal submatrix, and the stage of each of its rows [nz + neq + nin];
        kept in ``cache`` (a dict) when given."""
        if cache is not None and "template" in cache:
            return cache["template"]
        blocks = [[self.P, self.A.T], [self.A, None]]
        if self.ns:
            blocks = [[self.P, self.A.T, self.G.T], [self.A, None, None], [self.G, None, None]]
        H = self.H
        stage = np.concatenate([np.repeat(np.arange(H), self.nb), np.repeat(np.arange(H), self.nx),
                                np.repeat(np.arange(H), 2 * self.ns)])
        t = (sp.bmat(blocks, format="csr"), stage)
        if cache is not None:
            cache["template"] = t
        return t

    def _factor(self, lower, upper, rows, cache=None):
        """Sparse LU of the reduced KKT matrix of one active set (None if it is singular), with
        the index sets it needs; looked up in / stored to ``cache`` (a dict) when given."""
        import scipy.sparse.linalg as spla

        key, factors = None, None
        if cache is not None:
            key = b"".join(np.packbits(a).tobytes() for a in (lower, upper, rows))
            factors = cache.setdefault("factors", {})
            if key in factors:
                return factors[key]
        nz, neq = self.nz, self.neq
        fixed = lower | upper
        Fi, Bi = np.flatnonzero(~fixed), np.flatnonzero(fixed)
        Ri = np.flatnonzero(rows)
        keep = np.concatenate([Fi, nz + np.arange(neq), nz + neq + Ri])
        T, stage = self._kkt_template(cache)
        # factorized in stage order (each stage's variables, its equalities and G rows): the
        # matrix is then banded and SuperLU's natural ordering has the least fill (0.7 ms
        # against 1.1 ms for MMD at N = 3)
        perm = np.argsort(stage[keep], kind="stable")
        Kk = T[keep[perm]].tocsc()
        try:
            lu = spla.splu(Kk[:, keep[perm]], permc_spec="NATURAL")
            f = dict(lu=lu, Fi=Fi, Bi=Bi, Ri=Ri, keep_p=keep[perm], perm=perm, C=Kk[:, Bi])
        except RuntimeError:  # singular: the active constraints are linearly dependent
            f = None
        if factors is not None:
            if len(factors) >= KKT_CACHE_SIZE:
                factors.pop(next(iter(factors)))  # the oldest
            factors[key] = f
        return f

    def _polish(self, sol, lower, upper, rows, param=None, cache=None):
        """Solve the equality-constrained QP of one active set (and, with ``param`` = (db
        [neq, p], dw_bound [nz, p]), its parameter derivative) with one sparse LU.

        -> None if the reduced KKT matrix is singular, else dict: w [nz] (the minimizer with the
        active sides held as equalities), g [nz] = P w + c + A' y + G_a' z_a (the bound
        multipliers: z_bl = g on lower-active, z_bu = -g on upper-active variables), z_rows
        [n_active_rows], dw [nz, p] (or None).
        """
        f = self._factor(lower, upper, rows, cache)
        if f is None:
            return None
        k = sol.kkt
        nz, neq = self.nz, self.neq
        Fi, Bi, Ri, perm, C = f["Fi"], f["Bi"], f["Ri"], f["perm"], f["C"]
        w_B = np.where(lower, k["x_l"], k["x_u"])[Bi]
        r0 = np.concatenate([-k["c"], k["b"], k["h"]])[f["keep_p"]] - C @ w_B
        R = r0[:, None]
        if param is not None:
            db, dwb = param
            rp = np.zeros((perm.size, db.shape[1]))
            rp[Fi.size:Fi.size + neq] = db
            rp = rp[perm] - C @ dwb[Bi]
            R = np.column_stack([r0, rp])
        Xp = f["lu"].solve(R)
        X = np.empty_like(Xp)
        X[perm] = Xp  # back to the order of keep: free variables, equalities, active rows
        w = np.empty(nz)
        w[Fi], w[Bi] = X[:Fi.size, 0], w_B
        y = X[Fi.size:Fi.size + neq, 0]
        z_rows = X[Fi.size + neq:, 0]
        g = self.P @ w + k["c"] + self.A.T @ y
        if Ri.size:
            g += self.G[Ri].T @ z_rows
        dw = None
        if param is not None:
            dw = np.empty((nz, R.shape[1] - 1))
            dw[Fi], dw[Bi] = X[:Fi.size, 1:], param[1][Bi]
        return dict(w=w, g=g, z_rows=z_rows, dw=dw)

    def sensitivity(self, sol: QPSolution, d_dx0=None, d_daff=None, d_ulo=None, d_uhi=None,
                    max_corrections: int = 8, tol: float = 1e-9, cache: dict | None = None
                    ) -> "QPSensitivity":
        """Derivative of the first input du_0 of ``sol`` with respect to p parameters.

        The arguments are the parameters' derivatives of ``set_data``'s inputs (SI units, None:
        zero): d_dx0 [n_x, p] (dx_0, which enters b[:n_x] = Ad dx_0), d_daff [n_x, p] (the affine
        term, in every stage's b), d_ulo, d_uhi [n_u, p] (the stage-invariant input boxes).
        The state boxes, h and c are taken as constant.

        With the active set fixed the minimizer is that of the equality-constrained QP in which
        the active sides hold as equalities, an affine function of the data (b, the bounds);
        differentiating its KKT conditions gives, for the free variables F (the active bounds
        fix the others, B, at their bounds, dw_B = their bounds' derivatives):

            [P_FF  A_F'  G_aF'] [dw_F]   [-P_FB dw_B        ]
            [A_F   0     0    ] [dy  ] = [db - A_B dw_B     ]
            [G_aF  0     0    ] [dz_a]   [dh_a - G_aB dw_B  ]

        one sparse LU factorization (``scipy.sparse.linalg.splu``) and 1 + p right-hand sides.
        The first right-hand side solves the equality-constrained QP itself on the data kept
        in ``sol.kkt`` (the "polished" solution), which checks the active set read from the
        multipliers (``active_set``): the polished multipliers of the active sides must be
        >= 0 and the inactive sides must hold, to ``tol`` relative (to the largest multiplier,
        resp. 1 + |bound|).  Where they do not (an interior-point solve that stopped with
        some z and s both small, e.g. a soft-box solve after many iterations), the offending
        sides are switched (a primal-dual active-set step) and the system solved again, at
        most ``max_corrections`` times; ``QPSensitivity.corrections`` counts them.

        The derivative is one-sided where a side is weakly active (z = s = 0) and undefined
        where the active set changes; it is that of the exact minimizer, which the interior
        point approximates to ``QPSensitivity.gap``.

        ``cache``: a dict (empty at first) that the caller keeps while it differentiates
        several solutions of this QP, one per StageQP: it holds the KKT matrix's template and
        up to ``KKT_CACHE_SIZE`` factorizations by active set (oldest dropped), so solutions
        that share an active set share one factorization.  None: nothing is kept.

        -> QPSensitivity with du0 [n_u, p] in SI units (N m and Pa per unit of each parameter).
        """
        cols = [a for a in (d_dx0, d_daff, d_ulo, d_uhi) if a is not None]
        if not cols:
            raise ValueError("sensitivity needs at least one of d_dx0, d_daff, d_ulo, d_uhi")
        npar = np.shape(cols[0])[1]
        H, nx, nu, nb = self.H, self.nx, self.nu, self.nb
        for name, a, nr in (("d_dx0", d_dx0, nx), ("d_daff", d_daff, nx), ("d_ulo", d_ulo, nu),
                            ("d_uhi", d_uhi, nu)):
            if a is not None and np.shape(a) != (nr, npar):
                raise ValueError(f"{name} has shape {np.shape(a)}, expected {(nr, npar)}")
        # the data's derivatives: b (dx_0 in the first stage, d_aff in every stage) and the
        # input bounds, in the internal variables (du / s)
        db = np.zeros((self.neq, npar))
        if d_dx0 is not None:
            db[:nx] += self.Ad @ np.asarray(d_dx0, dtype=float)
        if d_daff is not None:
            db.reshape(H, nx, npar)[:] += np.asarray(d_daff, dtype=float)
        dxl = np.zeros((self.nz, npar))
        dxu = np.zeros((self.nz, npar))
        if d_ulo is not None:
            dxl.reshape(H, nb, npar)[:, :nu] = np.asarray(d_ulo, dtype=float) / self.s[:, None]
        if d_uhi is not None:
            dxu.reshape(H, nb, npar)[:, :nu] = np.asarray(d_uhi, dtype=float) / self.s[:, None]

        k = sol.kkt
        lower, upper, rows = self.active_set(sol)
        xl, xu, h = k["x_l"], k["x_u"], k["h"]
        Gm = self.G if self.ns else None
        corrections, consistent, out = 0, False, None
        while True:
            param = (db, np.where(lower[:, None], dxl, dxu))
            out = self._polish(sol, lower, upper, rows, param, cache)
            if out is None:
                break
            w, g = out["w"], out["g"]
            z_all = np.concatenate([g[lower], -g[upper], out["z_rows"]])
            zt = tol * max(1.0, float(np.abs(z_all).max(initial=0.0)))
            free = ~(lower | upper)
            drop_l, drop_u = lower & (g < -zt), upper & (-g < -zt)
            add_l = free & (xl - w > tol * (1 + np.abs(xl)))
            add_u = free & (w - xu > tol * (1 + np.abs(xu)))
            drop_r = np.zeros_like(rows)
            add_r = np.zeros_like(rows)
            if self.ns:
                drop_r[np.flatnonzero(rows)] = out["z_rows"] < -zt
                add_r = ~rows & (Gm @ w - h > tol * (1 + np.abs(h)))
            if not (drop_l.any() or drop_u.any() or add_l.any() or add_u.any()
                    or drop_r.any() or add_r.any()):
                consistent = True
                break
            if corrections == max_corrections:
                break
            corrections += 1
            lower = (lower & ~drop_l) | add_l
            upper = (upper & ~drop_u) | add_u
            rows = (rows & ~drop_r) | add_r
        margin = []
        for z, s_ in (("z_bl", "s_bl"), ("z_bu", "s_bu"), ("z_u", "s_u")):
            fin = np.isfinite(k[s_])
            margin.append(np.log10(np.maximum(k[z][fin], 1e-300) / np.maximum(k[s_][fin], 1e-300)))
        margin = float(np.abs(np.concatenate(margin)).min(initial=np.inf))
        if out is None or not consistent:
            return QPSensitivity(np.full((nu, npar), np.nan), False, math.nan, margin, corrections,
                                 (lower, upper, rows))
        gap = float(np.max(np.abs(out["w"] - k["x"])))
        return QPSensitivity(out["dw"][:nu] * self.s[:, None], True, gap, margin, corrections,
                             (lower, upper, rows), out["w"])


@dataclass
class QPSensitivity:
    """``StageQP.sensitivity``'s result.

    du0 [n_u, p]: d du_0 / d parameters (SI: N m and Pa per parameter unit; NaN when ``ok`` is
    False: a singular reduced KKT matrix, or no consistent active set within the allowed
    corrections).  gap: max |w_polished - w_IP| over the decision vector (internal variables:
    N m, kPa, rad, rad/s, m, m/s): how far the interior-point solution is from the exact
    minimizer of that active set.  margin: the smallest |log10(z / s)| over the solution's
    inequality sides (how clearly the multipliers read the active set; near 0 some side is
    ambiguous).  corrections: active-set switches the check needed (0: the multipliers' reading
    was consistent).  active: (lower [nz], upper [nz], rows [nin]) the active set used.
    w [nz]: the polished (exact) minimizer, internal variables.
    """

    du0: np.ndarray
    ok: bool
    gap: float
    margin: float
    corrections: int
    active: tuple
    w: np.ndarray | None = None
