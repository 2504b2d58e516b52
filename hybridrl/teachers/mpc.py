"""The two-timescale MPC (paper, "Two-timescale MPC"), solved with PIQP on the hot path.

Outer loop, every Ts = 20 ms (every 4th call at dt = 5 ms; tau and P_cmd are held in between):
a QP over H = 25 steps on the slow state x_slow = [theta, theta', L, L'] (4N) with the commanded
pressure as input u = [tau, P_cmd] (2N), linearized about the reference equilibrium
(``plant.linearize.linearize_slow`` + ``discretize``, zero-order hold at Ts), in deviation
coordinates about (x_slow* = [q_ref, 0], u_ff = [tau_0, P_0] - estimator) with the feedforward of
``teachers.feedforward`` (gravity + elastic holding inputs, eq. 5 at rest; optional Bouc-Wen
compensation):

    min  sum_k dx_k' Q dx_k + du_k' R du_k + dx_H' Q_f dx_H
    s.t. dx_{k+1} = Ad dx_k + Bd du_k,
         |tau| <= tau_max,  0 <= P_cmd <= P_max,  L_min <= L <= L_max,
         |theta_pitch| <= touching_angle - collision_margin     (every predicted state)

(the two state boxes soft, see "Soft state boxes" below; the input boxes are hard).

Q = diag([5e4, 500, 1e5, 100]) per segment, R = diag([500, 1e-4]) per segment (SI: rad, m, N m,
Pa), Q_f = the DARE solution of (Ad, Bd, Q, R) by default (``terminal="Q"`` uses Q).  The QP is
the sparse, stage-ordered form of ``teachers.qp`` (states as variables, dynamics as equalities,
input boxes as variable boxes, soft state boxes as stage-local rows with their slacks in the same
stage block), solved by PIQP's ``sparse_multistage`` KKT backend; it is set up once per
linearization and then only ``update(b, [h,] x_l, x_u)`` + ``solve()`` run.

Inner loop, every dt = 5 ms: the pressure loop (default the feedback-linearizing inversion of
eq. 4, lambda_P = 50 1/s) turns the held P_cmd into valve flow mdot.

Reference policy.  Each env keeps its own solver.  The matrices (Ad, Bd, Q_f) are re-linearized,
and that env's solver rebuilt, when its reference moved more than ``relin_tol`` = (rad, m) in any
joint angle or length from the point of the last linearization; in between, the deviation
coordinates follow the *current* reference sample exactly (x_slow*, the feedforward and all boxes
are recomputed every solve), only the Jacobians are reused.  A constant goal is therefore
linearized once; a tracking reference is re-linearized whenever it has moved 0.05 rad or 2 mm.

Soft state boxes (``soft_state``).  Far from the reference the linear prediction is poor and
the hard length and collision boxes can make the QP primal infeasible (e.g. home, L = 60 mm,
toward a goal with a bellows at 77 mm, where the Kresling crease is much stiffer; or a pitch joint
already beyond its bound and still turning outward).  The state boxes are therefore softened with
an exact penalty: one slack s >= 0 per softened component and stage (the pitch angles with a
finite touching angle and every length), rows dx - s <= x_hi and -dx - s <= -x_lo, and the cost
rho s + mu s^2 / 2.  rho = (1e7 per rad, 1e8 per m) (``SOFT_LINEAR``): the largest box multipliers
of the hard QP measured in closed-loop runs toward random feasible targets were 1.6e6 per m at
N = 3 (pitch boxes inactive there) and 3.3e6 per rad / 1.1e8 per m at N = 4, the latter from
nearly infeasible problems (multipliers grow without bound as a QP approaches infeasibility, so no
finite rho is exact on every feasible problem; there the soft QP relaxes a little and reports
it).  The soft QP then returns the hard solution whenever the hard QP is feasible with smaller
multipliers (tested: first inputs agree to < 1e-6 relative on the box-binding problems).
mu = the state's own tracking weight (5e4 per rad^2, 1e5 per m^2) only makes the slack block
strictly convex; at s = 0 it has zero slope and does not affect exactness.  The input boxes
(torque, pressure) stay hard: they are physical limits the commands are clipped to anyway.

Modes: ``"fallback"`` (default) solves the hard QP and, only if that fails, the soft QP on the
same data (its own PIQP solver, set up on first use); ``"always"`` solves only the soft QP;
``"off"`` is the hard problem.  By the exact-penalty property both soft modes give the same
commands; ``"fallback"`` is the default because the slack rows roughly double PIQP's
interior-point iterations on every solve (median 8 -> 15 to 18 at N = 3, docs/results_mpc.md)
while relaxations are rare.  A relaxed solve (any slack above ``slack_tol`` = (1e-5 rad, 1e-6 m))
is reported, not hidden: ``slack_active`` [B] counts them per env (``n_slack_active`` in total),
``max_violation_theta``/``max_violation_L`` [B] and ``max_violation`` (dict) hold the largest
predicted violation, ``slack_log`` keeps (step, env, theta violation rad, L violation m), the
solution's ``extra["relaxed"]`` is set and, in fallback mode, ``extra["hard_status"]`` keeps the
hard solve's status (``fallbacks`` [B] counts those).  The slack is the *predicted* violation
of the linear model, not a measured one.

Axial linearization error (``affine_correction``, default on; not in the paper).  The Kresling
crease force (eq. 2) is strongly nonlinear in L: linearized at 77 mm its stiffness is many times
the stiffness near the rest length, so from L = 60 mm the linear model predicts a huge extension
force that is not there, the QP answers with zero pressure and the arm stays at the wrong length
(soft boxes alone only turn the infeasibility into this deadlock).  Each solve therefore adds the
crease force's linearization error at the measured lengths, dF_i = F_c(L_i) - F_c(L_r,i) -
k*_i (L_i - L_r,i) (L_r the current reference length, k* the stiffness at the linearization
point, measured lengths clipped to the box), as a constant input offset over the horizon: it acts like a pressure change
-dF_i / A, i.e. an affine term d = Bd_P (-dF / A) in the prediction (an update of b only).  It is
second order in the deviation and zero at the reference, so the controller near its reference
is the paper's linear MPC (``affine_correction=False`` gives the plain linearization; the LQ
equivalence test uses it).  Only the crease force is corrected: holding the full slow model's
residual (rigid-body terms included) constant over the horizon destabilized the loop.

Disturbance observer (``observer``, default None here: the paper's MPC; the goal teacher of
``teachers.goal_teacher`` sets one up by default).  A ``teachers.observer.DisturbanceObserver``
estimates, every dt, the generalized force the controller's nominal model does not explain
(from a one-step prediction with that model and the input applied) and its estimate is
subtracted from the feedforward exactly like the paper's estimator's d_hat (the two add when
both are present): the input-disturbance model of offset-free MPC, whose target input is then
u_ff - d_hat.  On the nominal plant it reads zero (the model is the plant), so the paper's
controller is unchanged there; under a tip payload it removes the pitch sag that the MPC's
proportional stiffness (0.98-2.26 N m/rad, median 1.75, with the paper's weights on this model;
scripts/experiments/payload_stiffness.py) leaves
(docs/model.md, "Payload rejection").  Not in the paper.

Inertia scaling (``inertia_scaling``, default off here: the paper's MPC; the goal teacher of
``teachers.goal_teacher`` turns it on).  The QP predicts with the joint inertias of the
linearization posture q_lin, which far from it can be far from the arm's: at N = 2 the base yaw
of the upright arm (home, M_11 = 4.1e-4 kg m^2) is ten times lighter than at a bent goal, so the
QP's torque, held for Ts, spins it ten times faster than predicted and the yaw loop enters a
bang-bang limit cycle at +-tau_max (docs/model.md, "Controller: base-yaw inertia scaling").  With
the option the joint torques' deviation from the feedforward is scaled by the measured inertia
over the predicted one (eq. 5's M diagonal, joint rows j = 2 i),

    tau_i = clip(tau_ff,i + s_i du_tau,i),   s_i = M_jj(q) / M_jj(q_lin),

so that the joint accelerates as the QP predicted (exact for a decoupled row such as the N = 2
base yaw); s = 1 at q_lin, where the controller is the paper's.  The pressures are unchanged.
``sol.extra["inertia_scale"]`` keeps s [N] per solve.  Not in the paper.

Moving references (``reference_preview``, default off).  The reference velocity q_d' is the
finite difference of successive targets (zero on the first call and across jumps faster than
``max_ref_rate`` = (8 rad/s, 0.2 m/s), i.e. new goals).  When it is nonzero the QP tracks the
reference extrapolated along it over the horizon, r_k = [q_d + k Ts q_d', q_d'], through the
linear term of the cost (an update() of c; the matrices are unchanged).  The controller only sees
the current sample, so this is the only preview it has.  Constant goals have c = 0 (on the
states; the slacks' rho is constant).  The preview is a deviation from the paper's design, which
regulates to the current sample, and the LQR and PID baselines have no preview either, so the
RQ3 comparison must be run without it: it is off by default and kept as an option (it tracks a
ramp about 10x tighter, docs/results_mpc.md).

Reference lengths outside [L_min, L_max] are projected onto the box before linearizing (eq. 1
is undefined or arbitrarily stiff beyond it); joint angles beyond the collision limit are kept,
and the collision box then binds.  The estimator integrates against the unprojected target.

Failures.  A solve whose status is not "solved" or whose solution is non-finite holds the
previous (tau, P_cmd) and is counted per env (``failures``, ``n_failures``; ``solves``,
``n_solves``); the log ``failure_log`` keeps (step, env, status).  Before the first successful
solve the "previous command" is the feedforward clipped to the boxes.

Other choices.  The estimator (if any) is updated at every dt call and its value used at each
outer solve.  There is no warm start: PIQP 0.7.0's Python interface has none (its interior point
restarts from its own initial point), and the QP is small enough that it is not needed.  A
re-linearization costs about 60-90 ms (``linearize_slow``'s forward-mode Jacobians) plus about
2-5 ms of solver setup, paid once per reference; the hot path is update() + solve().
``act_normalized`` advances the controller like ``act`` (call one of the two per step).

Batch one (``fast``, default True).  One float64 CPU arm without autograd, estimator or observer
takes ``_act_one``: the same steps in numpy and Python floats (reference velocity, length
projection, outer step, the pressure loop's ``flow_floats``), with no torch op per call.  Its
inputs equal the torch path's to round-off (bitwise in the closed loops of
``tests/test_mpc.py`` and ``scripts/bench_mpc.py``); the state is shared, so the paths may
alternate.  Every other call takes the torch path, which is unchanged.  With ``inertia_scaling``
each outer step (either path) adds one batched ``mass_matrix`` call (torch).
Timings: ``solve_times``/``solve_cpu_times`` (each QP solve, wall / thread CPU, s) and
``outer_times`` (each env's whole outer step); ``record`` (a list) collects every solve's data.
"""

from __future__ import annotations

import math
import time

import numpy as np
import torch

from ..actions import commands_to_action
from ..plant.kinematics import touching_angle
from ..plant.dynamics import mass_matrix
from ..plant.kresling import crease_force
from ..plant.linearize import discretize, linearize_slow
from ..plant.params import ArmParams
from .feedforward import feedforward
from .pressure import _FLOAT_LOOPS, FeedbackLinearizingLoop
from .qp import BACKENDS, StageQP, terminal_weight


DEFAULT_SOLVER_SETTINGS = {"preconditioner_iter": 2, "preconditioner_reuse_on_update": True,
                           "tau": 0.999, "eps_duality_gap_abs": 1e-6}
# exact-penalty weights of the soft state boxes, per unit of violation [theta (1/rad), L (1/m)],
# and the slack above which a box counts as relaxed [rad, m]; see the module docstring
SOFT_LINEAR = (1e7, 1e8)
SOFT_MODES = ("fallback", "always", "off")
SLACK_TOL = (1e-5, 1e-6)
# the affine correction evaluates the crease force on Python floats up to this many channels
# (B envs x 2N lengths), on one batched torch call beyond
_FLOAT_EVALS = 16


class TwoTimescaleMPC:
    """Two-timescale MPC controller (``hybridrl.teachers.base.Controller``).

    p_model: the controller's (nominal) model.  x: [B, 6N] plant state, target: [B, 2N] joint
    target q_d (q order).  ``act`` -> u [B, 2N] = [tau_i, mdot_i].
    """

    def __init__(self, p_model: ArmParams, horizon: int = 25, Ts: float = 0.020, dt: float = 0.005,
                 pressure_loop=None, estimator=None, hysteresis_comp: bool = False,
                 collision_margin: float = 0.10, backend: str = "piqp", qp_solver: str = "piqp",
                 state_weights=(5e4, 500.0, 1e5, 100.0), input_weights=(500.0, 1e-4),
                 terminal: str = "dare", relin_tol=(0.05, 0.002), num_threads: int = 1,
                 solver_settings: dict | None = None, reference_preview: bool = False,
                 max_ref_rate=(8.0, 0.2), soft_state="fallback",
                 soft_linear=SOFT_LINEAR, soft_quadratic=None, slack_tol=SLACK_TOL,
                 affine_correction: bool = True, observer=None, inertia_scaling: bool = False):
        if backend not in BACKENDS:
            raise ValueError(f"backend={backend!r}; allowed: {BACKENDS}")
        if not (isinstance(horizon, int) and horizon >= 1):
            raise ValueError(f"horizon={horizon!r} must be a positive integer")
        if not (dt > 0 and Ts > 0):
            raise ValueError(f"need Ts > 0 and dt > 0, got Ts={Ts!r}, dt={dt!r}")
        every = int(round(Ts / dt))
        if every < 1 or abs(every * dt - Ts) > 1e-9:
            raise ValueError(f"Ts={Ts!r} must be a positive integer multiple of dt={dt!r}")
        if not (collision_margin >= 0):
            raise ValueError(f"collision_margin={collision_margin!r} must be >= 0 rad")
        if terminal not in ("dare", "Q"):
            raise ValueError(f"terminal={terminal!r}; allowed: 'dare', 'Q'")
        if len(state_weights) != 4 or len(input_weights) != 2:
            raise ValueError("state_weights needs 4 entries [theta, theta', L, L'] and "
                             "input_weights 2 entries [tau, P_cmd]")
        self.p = p_model
        self.horizon, self.Ts, self.dt, self.every = horizon, float(Ts), float(dt), every
        self.pressure_loop = FeedbackLinearizingLoop(50.0) if pressure_loop is None else pressure_loop
        self.estimator = estimator
        self.observer = observer  # teachers.observer.DisturbanceObserver or None (the paper's)
        self.hysteresis_comp = bool(hysteresis_comp)
        self.collision_margin = float(collision_margin)
        self.backend, self.qp_solver, self.terminal = backend, qp_solver, terminal
        self.relin_tol = (float(relin_tol[0]), float(relin_tol[1]))
        self.num_threads = int(num_threads)
        self.reference_preview = bool(reference_preview)
        if soft_state is True or soft_state is False:
            soft_state = "always" if soft_state else "off"
        if soft_state not in SOFT_MODES:
            raise ValueError(f"soft_state={soft_state!r}; allowed: {SOFT_MODES} (or True/False)")
        self.soft_mode = soft_state
        self.soft_state = soft_state != "off"
        self.affine_correction = bool(affine_correction)
        self.inertia_scaling = bool(inertia_scaling)
        if len(soft_linear) != 2 or len(slack_tol) != 2:
            raise ValueError("soft_linear and slack_tol need 2 entries [theta (rad), L (m)]")
        self.soft_linear = (float(soft_linear[0]), float(soft_linear[1]))
        if soft_quadratic is None:  # default: the state's own tracking weight
            soft_quadratic = (state_weights[0], state_weights[2])
        if len(soft_quadratic) != 2:
            raise ValueError("soft_quadratic needs 2 entries [theta (rad^-2), L (m^-2)]")
        self.soft_quadratic = (float(soft_quadratic[0]), float(soft_quadratic[1]))
        if not (min(self.soft_linear) > 0 and min(self.soft_quadratic) >= 0):
            raise ValueError(f"need soft_linear > 0 and soft_quadratic >= 0, got "
                             f"{self.soft_linear}, {self.soft_quadratic}")
        self.slack_tol = (float(slack_tol[0]), float(slack_tol[1]))
        self.max_ref_rate = (float(max_ref_rate[0]), float(max_ref_rate[1]))
        self._ref_rate_lim = np.tile(self.max_ref_rate, p_model.n)  # [2N] (rad/s, m/s)
        # PIQP settings beyond kkt_solver/num_threads.  Default: 2 Ruiz equilibration passes
        # instead of 10, which takes the median interior-point iterations from 9 to 7 on the
        # closed-loop problems at N = 3 and moves the first input by < 1 Pa and < 1e-7 N m
        # (docs/results_mpc.md); and the Ruiz scaling of the setup kept on update(): it depends
        # only on the matrices P, A, G (the cost is not scaled), which update() never changes,
        # so recomputing it on every solve gave the same scaling (identical solutions, measured)
        # at the cost of the passes; and the interior point's fraction to the boundary tau =
        # 0.999 instead of 0.99 (longer steps): median iterations 8 -> 6 on the closed-loop N = 3
        # problems, first inputs within 0.006 Pa and 1e-7 N m of the tau = 0.99 solutions (the
        # same spread as between other settings at the default tolerances), settled outcomes
        # identical per goal (docs/results_mpc.md); and the absolute duality-gap tolerance
        # eps_duality_gap_abs = 1e-6 instead of 1e-8 (issue 22): near the target the cost is
        # small, the relative gap term (1e-9 |cost|) vanishes and the absolute 1e-8 was the last
        # test to pass, one interior-point iteration after the residuals had; median iterations
        # 6 -> 5 on the closed-loop N = 3 problems, first inputs within 3e-6 Pa and 1e-9 N m
        # of the 1e-8 solutions (docs/results_mpc.md).  Pass {} for PIQP's defaults.
        self.solver_settings = (dict(DEFAULT_SOLVER_SETTINGS) if solver_settings is None
                                else dict(solver_settings))
        n = p_model.n
        self.Q = np.diag(np.tile(np.asarray(state_weights, dtype=float), n))
        self.R = np.diag(np.tile(np.asarray(input_weights, dtype=float), n))
        self._p_scale = np.tile([1.0, 1e3], n)  # pressure inputs in kPa inside the QP
        # stage-invariant parts of the boxes (absolute coordinates)
        th_lim = np.full(n, np.inf)
        for i in range(n):
            t = touching_angle(p_model, i)
            if not math.isinf(t):
                th_lim[i] = t - self.collision_margin
        if np.any(th_lim <= 0):
            raise ValueError(f"collision_margin={collision_margin!r} rad leaves no admissible pitch "
                             f"angle (touching angles {[touching_angle(p_model, i) for i in range(n)]})")
        self.theta_limit = th_lim  # [N] rad, |theta_i| bound (inf on yaw joints)
        # softened state components (slow-state index 4 i + 0: theta_i, 4 i + 2: L_i): every
        # bounded one, i.e. the pitch angles and all lengths
        soft = [4 * i for i in range(n) if not math.isinf(th_lim[i])] + [4 * i + 2 for i in range(n)]
        self._soft_idx = np.sort(np.asarray(soft, dtype=np.int64)) if self.soft_state else None
        if self.soft_state:
            is_L = (self._soft_idx % 4) == 2
            self._soft_rho = np.where(is_L, self.soft_linear[1], self.soft_linear[0])
            self._soft_mu = np.where(is_L, self.soft_quadratic[1], self.soft_quadratic[0])
            self._soft_tol = np.where(is_L, self.slack_tol[1], self.slack_tol[0])
            self._soft_is_L = is_L
        # act() on one float64 CPU arm runs in numpy and floats (``_act_one``); False: always torch
        self.fast = True
        self.record = None  # set to a list to record every solve (benchmarks)
        self.qp_hook = None  # test hook: f(env, StageQP) called before every solve
        self.relinearizations = 0  # lifetime count of linearizations (solver rebuilds)
        self.reset(1)

    # ------------------------------------------------------------------------------------------
    def reset(self, batch: int) -> None:
        """Clear the held commands, counters and estimator for ``batch`` envs (solvers are kept
        per env index and reused while the reference stays within ``relin_tol``)."""
        if not (isinstance(batch, int) and batch >= 1):
            raise ValueError(f"batch={batch!r} must be a positive integer")
        self.batch = batch
        self._k = 0
        old = getattr(self, "_qps", [])
        self._qps = (list(old) + [None] * batch)[:batch]
        old_lin = getattr(self, "_q_lin", [])
        self._q_lin = (list(old_lin) + [None] * batch)[:batch]
        self._ff_cache = [None] * batch
        self._prev_target = None
        self._ref_vel = None
        self.last_tau = None
        self.last_P_cmd = None
        self._P_floats = self._tau_floats = None  # the held commands as floats (batch-1 path)
        self.failures = np.zeros(batch, dtype=np.int64)
        self.slack_active = np.zeros(batch, dtype=np.int64)  # solves with a relaxed state box
        self.fallbacks = np.zeros(batch, dtype=np.int64)  # hard solves that failed -> soft solve
        self.max_violation_theta = np.zeros(batch)  # largest predicted pitch-box violation, rad
        self.max_violation_L = np.zeros(batch)  # largest predicted length-box violation, m
        self.slack_log = []  # (step, env, max theta violation rad, max L violation m)
        self.solves = np.zeros(batch, dtype=np.int64)
        self.failure_log = []
        self.last_solutions = [None] * batch
        self.solve_times = []  # wall time of each StageQP.solve (s)
        self.solve_cpu_times = []  # thread CPU time of each StageQP.solve (s)
        self.outer_times = []  # wall time of each env's whole outer step (s)
        self.pressure_loop.reset(batch)
        if self.estimator is not None:
            self.estimator.reset(batch)
        if self.observer is not None:
            self.observer.reset(batch)
        self._u_prev = None  # the input applied over the last step (the observer's)

    @property
    def n_failures(self) -> int:
        return int(self.failures.sum())

    @property
    def n_solves(self) -> int:
        return int(self.solves.sum())

    @property
    def n_slack_active(self) -> int:
        """Solves (all envs) that relaxed a state box since the last reset."""
        return int(self.slack_active.sum())

    @property
    def max_violation(self) -> dict:
        """Largest predicted state-box violation over all envs since the last reset:
        {"theta_rad": pitch (collision) box, "L_m": length box}."""
        return dict(theta_rad=float(self.max_violation_theta.max(initial=0.0)),
                    L_m=float(self.max_violation_L.max(initial=0.0)))

    # ------------------------------------------------------------------------------------------
    def _linearize(self, i: int, q_ref: np.ndarray) -> StageQP:
        """Slow model at q_ref [2N] -> a new StageQP for env i."""
        A, B, xs, us = linearize_slow(self.p, torch.as_tensor(q_ref, dtype=torch.float64))
        Ad, Bd = discretize(A, B, self.Ts)
        Ad, Bd = Ad.numpy(), Bd.numpy()
        S = np.diag(self._p_scale)
        Qf, used = terminal_weight(Ad, Bd @ S, self.Q, S @ self.R @ S, self.terminal)
        qp = StageQP(Ad, Bd, self.Q, self.R, Qf, self.horizon, self._p_scale, backend=self.backend,
                     qp_solver=self.qp_solver, num_threads=self.num_threads,
                     solver_settings=self.solver_settings,
                     **(self._soft_kwargs() if self.soft_mode == "always" else {}))
        qp.terminal_used = used
        # for the affine correction: crease stiffness k* = dF_c/dL at the linearization point
        Ls = torch.as_tensor(q_ref[1::2], dtype=torch.float64)
        z0 = torch.zeros_like(Ls)
        # (F_c is elementwise in L, so the gradient of its sum is the Jacobian's diagonal; reverse
        # mode, because torch's forward-mode AD scripts its decompositions with TorchScript)
        with torch.enable_grad():
            Lg = Ls.clone().requires_grad_(True)
            (k_star,) = torch.autograd.grad(crease_force(self.p, Lg, z0).sum(), Lg)
        qp.k_star = k_star.numpy()
        qp.Bd_P = Bd[:, 1::2]  # SI columns of the pressure inputs
        # joint inertias M_jj(q_ref) of the model the QP predicts with (eq. 5), for the
        # inertia scaling of the joint torques (``inertia_scaling``)
        qp.M_joint = mass_matrix(self.p, torch.as_tensor(q_ref, dtype=torch.float64)
                                 ).diagonal()[0::2].numpy().copy()
        if self.soft_mode == "fallback":  # the soft twin, set up on its first use
            qp.soft_twin = qp.like(**self._soft_kwargs())
        self._qps[i], self._q_lin[i] = qp, q_ref.copy()
        self.relinearizations += 1
        return qp

    def _soft_kwargs(self) -> dict:
        """StageQP arguments of the soft state boxes (empty for the hard problem)."""
        if not self.soft_state:
            return {}
        return dict(soft_idx=self._soft_idx, soft_linear=self._soft_rho,
                    soft_quadratic=self._soft_mu)

    def _needs_relin(self, i: int, q_ref: np.ndarray) -> bool:
        if self._qps[i] is None:
            return True
        d = np.abs(q_ref - self._q_lin[i])
        return bool(d[0::2].max() > self.relin_tol[0] or d[1::2].max() > self.relin_tol[1])

    def _feedforward(self, tg: np.ndarray, xs: np.ndarray):
        """(tau_0, P_0) [B, N] (numpy) at the targets tg [B, 2N] (cached per env while its
        target is unchanged); xs [B, 6N] the state (for the hysteresis compensation)."""
        p = self.p
        if self.hysteresis_comp:
            s = torch.from_numpy(xs).unflatten(-1, (p.n, 6))
            tau0, P0 = feedforward(p, torch.from_numpy(tg), z=s[..., 5], hysteresis_comp=True,
                                   L=s[..., 2])
            return tau0.numpy(), P0.numpy()
        cache = self._ff_cache
        miss = [i for i in range(self.batch) if cache[i] is None
                or not np.array_equal(cache[i][0], tg[i])]
        if miss:
            tau0, P0 = feedforward(p, torch.from_numpy(tg[miss]))
            for j, i in enumerate(miss):
                cache[i] = (tg[i].copy(), tau0[j].numpy().copy(), P0[j].numpy().copy())
        if self.batch == 1:
            return cache[0][1][None], cache[0][2][None]
        tau0 = np.stack([cache[i][1] for i in range(self.batch)])
        P0 = np.stack([cache[i][2] for i in range(self.batch)])
        return tau0, P0

    def _reference_velocity(self, t: np.ndarray) -> np.ndarray:
        """Finite difference of successive targets t [B, 2N] (numpy), q_d' [B, 2N]; zero on the
        first call and on channels that changed faster than ``max_ref_rate`` (rad/s, m/s): a
        jump (new goal), not a trajectory."""
        prev, self._prev_target = self._prev_target, t.copy()
        if prev is None or prev.shape != t.shape:
            return np.zeros_like(t)
        v = (t - prev) / self.dt
        return np.where(np.abs(v) > self._ref_rate_lim, 0.0, v)

    def _outer(self, x: np.ndarray, tg: np.ndarray, d_hat):
        """One outer step of every env: x [B, 6N], tg [B, 2N] (the box-projected target) and
        d_hat [B, 2N] or None, numpy float64."""
        p, n = self.p, self.p.n
        tau_ff, P_ff = self._feedforward(tg, x)
        if d_hat is not None:
            tau_ff = tau_ff - d_hat[:, 0::2]
            P_ff = P_ff - d_hat[:, 1::2] / p.area
        B = self.batch
        xs = x.reshape(B, n, 6)
        if self.last_tau is None:
            self._tau = np.clip(tau_ff, -p.tau_max, p.tau_max)
            self._P = np.clip(P_ff, 0.0, p.P_max)
        t_shared = time.perf_counter()
        # deviation coordinates and boxes of every env at once (the same elementwise arithmetic
        # as one env at a time; each env's QP gets its rows)
        th_ref, L_ref = tg[:, 0::2], tg[:, 1::2]  # [B, N]
        x_star = np.zeros((B, n, 4))
        x_star[..., 0], x_star[..., 2] = th_ref, L_ref
        x_slow = xs[:, :, :4].reshape(B, -1)
        dx0_all = x_slow - x_star.reshape(B, -1)
        u_lo_all = np.stack([-p.tau_max - tau_ff, -P_ff], -1).reshape(B, -1)
        u_hi_all = np.stack([p.tau_max - tau_ff, p.P_max - P_ff], -1).reshape(B, -1)
        x_lo_all = np.full((B, n, 4), -np.inf)
        x_hi_all = np.full((B, n, 4), np.inf)
        x_lo_all[..., 0], x_hi_all[..., 0] = -self.theta_limit - th_ref, self.theta_limit - th_ref
        x_lo_all[..., 2], x_hi_all[..., 2] = p.L_min - L_ref, p.L_max - L_ref
        x_lo_all, x_hi_all = x_lo_all.reshape(B, -1), x_hi_all.reshape(B, -1)
        x_star = x_star.reshape(B, -1)
        t_shared = (time.perf_counter() - t_shared) / B  # each env's share, in its outer time
        t_lin = np.zeros(B)
        relins = [False] * B
        for i in range(B):  # (re)linearize where the reference moved: the QPs of this step
            if self._needs_relin(i, tg[i]):
                t0 = time.perf_counter()
                self._linearize(i, tg[i])
                relins[i] = True
                t_lin[i] = time.perf_counter() - t0
        qps = self._qps
        d_aff_all = None
        if self.affine_correction:
            t0 = time.perf_counter()
            d_aff_all = self._affine_terms(qps, x_slow, dx0_all)
            t_shared += (time.perf_counter() - t0) / B
        s_tau = None
        if self.inertia_scaling:
            t0 = time.perf_counter()
            s_tau = self._inertia_scale(qps, xs)
            t_shared += (time.perf_counter() - t0) / B
        for i in range(B):
            t0 = time.perf_counter()
            relin = relins[i]
            qp = qps[i]
            first = qp.backend == "piqp" and qp._solver is None  # includes the solver setup
            dx0, u_lo, u_hi = dx0_all[i], u_lo_all[i], u_hi_all[i]
            x_lo, x_hi = x_lo_all[i], x_hi_all[i]
            x_ref = None
            v = self._ref_vel[i]
            if self.reference_preview and np.any(v != 0):
                # the reference extrapolated along its current velocity over the horizon:
                # r_k = [q_d + k Ts q_d' - q_d, q_d'] in the deviation coordinates about q_d
                kT = self.Ts * np.arange(1, self.horizon + 1)[:, None, None]
                r = np.zeros((self.horizon, n, 4))
                r[..., 0] = kT[..., 0] * v[0::2]
                r[..., 1] = v[0::2]
                r[..., 2] = kT[..., 0] * v[1::2]
                r[..., 3] = v[1::2]
                x_ref = r.reshape(self.horizon, -1)
            d_aff = None if d_aff_all is None else d_aff_all[i]
            args = (dx0, u_lo, u_hi, x_lo, x_hi, x_ref, d_aff)
            if self.qp_hook is not None:
                self.qp_hook(i, qp)
            sol = qp.solve(*args)
            qp_used = qp
            if not sol.ok and self.soft_mode == "fallback":
                # the hard problem failed: solve the exact-penalty soft problem (equal to the hard
                # one wherever that is feasible), with the same data
                tw = qp.soft_twin
                if self.qp_hook is not None:
                    self.qp_hook(i, tw)
                first = first or tw._solver is None
                hard = sol
                sol = tw.solve(*args)
                sol.t_total += hard.t_total
                sol.t_cpu += hard.t_cpu
                sol.extra["hard_status"] = hard.status
                sol.iterations += max(hard.iterations, 0)
                self.fallbacks[i] += 1
                qp_used = tw
            self.solves[i] += 1
            self.solve_times.append(sol.t_total)
            self.solve_cpu_times.append(sol.t_cpu)
            u_ff = np.stack([tau_ff[i], P_ff[i]], -1).reshape(-1)
            sol.extra.update(x_star=x_star[i], u_ff=u_ff, step=self._k,
                             relinearized=relin, setup=first,
                             inertia_scale=None if s_tau is None else s_tau[i].copy(),
                             M_joint=getattr(qp, "M_joint", None))
            self.last_solutions[i] = sol
            if sol.ok:
                if self.soft_state and sol.slack.size:
                    viol = sol.slack.max(0)  # [n_s] over the horizon
                    if np.any(viol > self._soft_tol):
                        vt = float(viol[~self._soft_is_L].max(initial=0.0))
                        vL = float(viol[self._soft_is_L].max(initial=0.0))
                        self.slack_active[i] += 1
                        self.max_violation_theta[i] = max(self.max_violation_theta[i], vt)
                        self.max_violation_L[i] = max(self.max_violation_L[i], vL)
                        self.slack_log.append((self._k, i, vt, vL))
                        sol.extra["relaxed"] = True
                du0 = sol.du[0]
                if s_tau is not None:
                    du0 = du0.copy()
                    du0[0::2] *= s_tau[i]
                u0 = u_ff + du0
                self._tau[i] = np.clip(u0[0::2], -p.tau_max, p.tau_max)
                self._P[i] = np.clip(u0[1::2], 0.0, p.P_max)
            else:
                self.failures[i] += 1
                self.failure_log.append((self._k, i, sol.status))
            t_outer = time.perf_counter() - t0 + t_shared + t_lin[i]
            self.outer_times.append(t_outer)
            if self.record is not None:
                self.record.append(dict(env=i, qp=qp_used, dx0=dx0, u_lo=u_lo, u_hi=u_hi,
                                        x_lo=x_lo, x_hi=x_hi, sol=sol,
                                        outer=t_outer, x_ref=x_ref, d_aff=d_aff))

    def _inertia_scale(self, qps, xs: np.ndarray) -> np.ndarray:
        """s [B, N] = M_jj(q) / M_jj(q_ref): the joints' inertia at the measured posture over
        the linearization point's (eq. 5's M diagonal, joint rows).  xs [B, N, 6]."""
        q = np.stack([xs[..., 0], xs[..., 2]], -1).reshape(xs.shape[0], -1)
        with torch.no_grad():
            Mq = mass_matrix(self.p, torch.from_numpy(q)).diagonal(dim1=-2, dim2=-1)[:, 0::2]
        return Mq.numpy() / np.stack([qp.M_joint for qp in qps])

    def _affine_term(self, qp: StageQP, x_slow: np.ndarray, dx0: np.ndarray) -> np.ndarray:
        """Discrete affine term d [4N] of the crease-force linearization error at the measured
        lengths, held over the horizon: dF_i = F_c(L_i) - F_c(L_r,i) - k*_i (L_i - L_r,i) (eq. 2,
        ``kresling.crease_force`` at z = 0 as in the linearization) acts on L_i like a pressure
        change -dF_i / A, so d = Bd[:, P columns] (-dF / A).  One env: x_slow, dx0 [4N]."""
        return self._affine_terms([qp], x_slow[None], dx0[None])[0]

    def _affine_terms(self, qps, x_slow: np.ndarray, dx0: np.ndarray) -> np.ndarray:
        """``_affine_term`` of B envs at once: qps [B] (each env's QP: its k* and Bd_P),
        x_slow, dx0 [B, 4N] -> d [B, 4N]."""
        # measured lengths beyond the extension box are evaluated on it (eq. 1 is undefined or
        # arbitrarily stiff beyond it); a non-finite force leaves the term out
        # about the current reference length L_r (the feedforward holds F_c(L_r) exactly), with
        # the stiffness k* of the linearization point (the QP's Jacobians)
        p, n = self.p, self.p.n
        Lm = np.clip(x_slow[:, 2::4], p.L_min, p.L_max)
        Lr = x_slow[:, 2::4] - dx0[:, 2::4]
        if Lm.size <= _FLOAT_EVALS:
            # a few channels: eq. (2) on Python floats (a torch op costs microseconds of
            # dispatch; the float path runs the same formula, ``plant.arrays``)
            F = np.array([[crease_force(p, v, 0.0) for v in row]
                          for row in np.concatenate([Lm, Lr], 1).tolist()]).reshape(-1, 2 * n)
        else:
            L = torch.from_numpy(np.ascontiguousarray(np.concatenate([Lm, Lr], 1)))
            with torch.no_grad():
                F = crease_force(p, L, torch.zeros_like(L)).numpy()
        k_star = np.stack([qp.k_star for qp in qps])
        dF = F[:, :n] - F[:, n:] - k_star * (Lm - Lr)
        dF = np.where(np.isfinite(dF), dF, 0.0)
        out = np.empty_like(x_slow)
        for i, qp in enumerate(qps):
            out[i] = qp.Bd_P @ (-dF[i] / p.area)
        return out

    def predicted(self, i: int = 0):
        """The last QP solution of env i in absolute coordinates.

        -> (x_pred [H, 4N] predicted slow states x_1 .. x_H, u_pred [H, 2N] = [tau, P_cmd]).
        """
        sol = self.last_solutions[i]
        if sol is None:
            raise RuntimeError("no outer solve has run yet for this env")
        return sol.extra["x_star"] + sol.dx, sol.extra["u_ff"] + sol.du

    # ------------------------------------------------------------------------------------------
    def act(self, x: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """x: [B, 6N], target: [B, 2N] -> u [B, 2N] = [tau_i, mdot_i] for this dt step."""
        p = self.p
        if x.dim() != 2 or x.shape[-1] != p.nx or target.shape != (x.shape[0], p.nq):
            raise ValueError(f"need x [B, {p.nx}] and target [B, {p.nq}], got {tuple(x.shape)} "
                             f"and {tuple(target.shape)}")
        if x.shape[0] != self.batch:
            raise ValueError(f"batch {x.shape[0]} != reset batch {self.batch}; call reset first")
        if self._float_step(x, target):
            return self._act_one(x, target)
        xd = x.detach().to(torch.float64, copy=False).cpu()
        td = target.detach().to(torch.float64, copy=False).cpu()
        d_hat = None
        if self.estimator is not None:
            s = xd.unflatten(-1, (p.n, 6))
            q = torch.stack([s[..., 0], s[..., 2]], -1).flatten(-2)
            d_hat = self.estimator.update(q, td)
        if self.observer is not None:
            d_obs = self.observer.update(xd, self._u_prev)
            d_hat = d_obs if d_hat is None else d_hat + d_obs
        self._advance(xd.numpy(), td.numpy(), None if d_hat is None else d_hat.numpy())
        mdot = self.pressure_loop.flow(p, xd, self.last_P_cmd)
        u = torch.stack([self.last_tau, mdot], -1).flatten(-2)
        if self.observer is not None:
            self._u_prev = u
        return u.to(dtype=x.dtype, device=x.device)

    def _advance(self, xn: np.ndarray, tn: np.ndarray, d_hat: np.ndarray | None) -> None:
        """The step both ``act`` paths share (numpy float64): the reference velocity and, on
        every ``every``-th call, the outer step, whose held commands become ``last_tau`` and
        ``last_P_cmd``.  xn [B, 6N], tn [B, 2N], d_hat [B, 2N] or None."""
        p = self.p
        vel = self._reference_velocity(tn)
        if self._k % self.every == 0:
            self._ref_vel = vel
            # reference lengths outside the extension box are projected onto it: beyond it the
            # Kresling geometry (eq. 1) stiffens without bound and the holding pressure is
            # meaningless; the joint angles are kept (the QP's collision box then binds)
            tq = tn.copy()
            np.clip(tq[:, 1::2], p.L_min, p.L_max, out=tq[:, 1::2])
            self._outer(xn, tq, d_hat)
            self.last_tau = torch.from_numpy(self._tau.copy())
            self.last_P_cmd = torch.from_numpy(self._P.copy())
            self._P_floats = None  # the batch-1 path's float copies are stale
        self._k += 1

    def _float_step(self, x: torch.Tensor, target: torch.Tensor) -> bool:
        """Whether this call takes the batch-1 path: one float64 CPU arm without autograd, no
        estimator or observer (their updates are torch code), and a pressure loop with
        ``flow_floats``."""
        return (self.fast and x.shape[0] == 1 and x.dtype is torch.float64
                and target.is_floating_point() and x.is_cpu and target.is_cpu
                and not (x.requires_grad or target.requires_grad)
                and self.estimator is None and self.observer is None
                and type(self.pressure_loop) in _FLOAT_LOOPS)

    def _act_one(self, x: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """``act`` for one arm (``_float_step``) in numpy and Python floats: the same
        reference velocity, box projection, outer step and pressure loop (``flow_floats``,
        the same eq. (4) inversion channel by channel) as the torch path, without a torch op
        per step.  x [1, 6N], target [1, 2N] -> u [1, 2N] float64."""
        p = self.p
        xn = x.detach().numpy()
        tn = target.detach().numpy()
        if tn.dtype != np.float64:
            tn = tn.astype(np.float64)
        self._advance(xn, tn, None)
        if self._P_floats is None:  # the held commands as floats, once per outer step
            self._P_floats, self._tau_floats = self._P[0].tolist(), self._tau[0].tolist()
        mdot = self.pressure_loop.flow_floats(p, xn[0].tolist(), self._P_floats)
        u = np.empty((1, p.nq))
        u[0, 0::2] = self._tau_floats
        u[0, 1::2] = mdot
        return torch.from_numpy(u)

    def act_normalized(self, x: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """One controller step (as ``act``), returned as the student's action a [B, 2N] in
        [-1, 1] through the exact inverse action map of the held (tau, P_cmd)."""
        self.act(x, target)
        a = commands_to_action(self.p, self.last_tau, self.last_P_cmd)
        return a.to(dtype=x.dtype, device=x.device)
