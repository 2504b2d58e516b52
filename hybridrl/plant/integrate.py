"""Time integration of the coupled model: ``step(p, x, u, dt)``.

Scheme (chosen by the convergence study in ``docs/integrator_study.md``,
``scripts/convergence_study.py``): ``p.substeps`` substeps of h = dt / substeps per call, the
input held (zero-order hold).  Each substep

1. q'' = M^-1 (tau_gen - b - F_elastic - B_damp q') with the rigid-body terms M^-1 and
   b = C q' + G refreshed every ``p.rigid_every`` substeps (multirate: the rigid chain's terms
   change on the slow time scale, the bellows' spring, gas and hysteresis forces on the fast
   one and are evaluated every substep); semi-implicit (symplectic) Euler: q' += h q'',
   q += h q';
2. the extension box: L is clipped to [L_min, L_max] and the velocity component into the wall
   is removed (a perfectly inelastic end stop, so the clip never adds energy);
3. eq. (4): the volume term exactly ((P + P_atm) V^kappa conserved), the valve flow by Euler;
4. eq. (3): the exact rate-independent Bouc-Wen update for the twist increment phi(L+) - phi(L).

Implementation: the state is held batch-last ("structure of arrays", [N, B] per coordinate)
inside the substep loop, so that every torch op is a contiguous elementwise op or a reduction
over a short leading axis (on the CPU a tiny-matrix bmm or a reduction over a small last
dimension costs hundreds of microseconds at B = 4096); M^-1 comes from a batch-last
Gauss-Jordan elimination (M is symmetric positive definite, no pivoting needed) and is applied
as a sum over its leading axis.
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor
from functools import lru_cache
from types import SimpleNamespace

import torch

from .dynamics import _chain_constants, rigid_terms_soa
from .params import ArmParams


STOP_EPS = 1e-7  # m, a bellows this close to a stop rests on it (float32 resolves 8 nm at L_max)
STOP_ITERS = 3  # active-set passes of the end-stop impulses (a neighbour's impulse may add one)


def clip_box(p: ArmParams, L: torch.Tensor, Ld: torch.Tensor):
    """Clip L to [L_min, L_max] with the velocity into the stop removed.  [...] -> (L, Ld).

    A perfectly inelastic end stop: where L was outside the box, the component of L' that
    points further out is set to zero; L' pointing back into the box is kept.
    """
    Lc = L.clamp(p.L_min, p.L_max)
    s = torch.sign(L - Lc)  # +1 above L_max, -1 below L_min, 0 inside
    return Lc, Ld - s * (Ld * s).clamp_min(0.0)


@lru_cache(maxsize=256)
def _consts(p: ArmParams, dtype: torch.dtype, device: torch.device, h: float):
    """The scalars of the substep loop as 0-dim tensors (a Python number operand costs a
    wrap-and-convert on every CPU op, several times the op itself at small batch)."""
    def t(v):
        return torch.tensor(float(v), dtype=dtype, device=device)
    phi0 = math.acos(1 - (p.b_crease**2 - p.L_rest**2) / (2 * p.R_plate**2)) - p.delta
    return SimpleNamespace(
        one=t(1.0), b2=t(p.b_crease**2), k_c=t(0.5 / p.R_plate**2), k_d=t(-1.0 / p.R_plate**2),
        delta=t(p.delta), phi0=t(phi0), a_phi=t(p.alpha * p.K_phi), a_z=t((1 - p.alpha) * p.K_phi),
        area=t(p.area), V_dead=t(p.V_dead), P_atm=t(p.P_atm), kappa=t(p.kappa),
        damp_L=t(p.damp_L), L_max=t(p.L_max), L_min=t(p.L_min), big=t(1e20), inv_h=t(1.0 / h),
        L_max_in=t(p.L_max - STOP_EPS), L_min_in=t(p.L_min + STOP_EPS),
        d_th=torch.tensor(p.damp_theta, dtype=dtype, device=device).unsqueeze(-1))


def _geometry(p: ArmParams, L: torch.Tensor, K=None):
    """phi(L) and dphi/dL(L) of eq. (1) sharing one evaluation of cos(delta + phi)."""
    if K is None:
        K = _consts(p, L.dtype, L.device, p.dt)
    c = (L * L - K.b2) * K.k_c + K.one
    phi = torch.arccos(c.clamp(-1.0, 1.0))
    if p.delta != 0.0:
        phi = phi - K.delta
    dphi = L / torch.sqrt((K.one - c * c).clamp_min(1e-12)) * K.k_d
    return phi, dphi


def _bouc_wen(beta: float, z: torch.Tensor, dpsi: torch.Tensor, one=None) -> torch.Tensor:
    """Exact rate-independent Bouc-Wen update of eq. (3) (n = 1, gamma = beta, A = 2 beta).

    dz/dpsi = 2 beta - |z| beta (1 + sign(dpsi z)).  In the direction of motion s = sign(dpsi),
    w = s z obeys dw/d|psi| = 2 beta (1 - w) when loading (w >= 0) and 2 beta when unloading
    (w < 0).  With w_lin = w + 2 beta |dpsi| (the unloading line) the exact result is
    w+ = w_lin where w_lin <= 0, and 1 - (1 - max(w, 0)) exp(max(w, 0) - w_lin) after the
    crossing (or when loading from the start), which is written without branches as
    w+ = 1 - (1 - w^+) exp(w^+ - w_lin^+) + min(w_lin, 0).  A zero increment leaves z unchanged.
    """
    if one is None:
        one = _consts_one(z.dtype, z.device)
    # s = sign(dpsi) with s = +1 at dpsi = 0 (where z is returned unchanged for either sign:
    # s w_new = s s z), written as a where so that the ONNX exporter has an op for it
    s = torch.where(dpsi < 0, -one, one)
    w = s * z
    w_lin = torch.addcmul(w, dpsi, s, value=2.0 * beta)
    wp = w.clamp_min(0.0)
    e = torch.exp(wp - w_lin.clamp_min(0.0))
    w_new = (one - (one - wp) * e) + w_lin.clamp_max(0.0)
    return (s * w_new).clamp(-1.0, 1.0)


@lru_cache(maxsize=16)
def _consts_one(dtype, device):
    return torch.ones((), dtype=dtype, device=device)


def _inverse_spd(M: torch.Tensor) -> torch.Tensor:
    """Inverse of a batch-last symmetric positive definite matrix.  M: [n, n, B] -> [n, n, B].

    Gauss-Jordan elimination on the rows [M | I] without pivoting (stable for SPD matrices).
    """
    n = M.shape[0]
    eye = torch.eye(n, dtype=M.dtype, device=M.device).view(n, n, *([1] * (M.dim() - 2)))
    rows = list(torch.cat([M, eye.expand_as(M)], 1).unbind(0))  # n x [2n, B]
    for k in range(n):
        piv = rows[k] / rows[k][k]
        for i in range(n):
            if i != k:
                rows[i] = torch.addcmul(rows[i], piv, rows[i][k], value=-1.0)
        rows[k] = piv
    return torch.stack([r[n:] for r in rows])


def _stop_impulses(thd, Ld, v_lo, v_hi, col_th, W, iters=STOP_ITERS, branch_free=False):
    """Inelastic end-stop impulses: keep v_lo <= L' <= v_hi (all [N, B]).

    The bellows whose L' is out of bounds form the active set A; the impulses mu on their L
    coordinates solve W_AA mu = clamp(L') - L' with W = (M^-1)_LL, and q' += M^-1 E_A mu puts
    every active L' on its bound while moving all other velocities consistently with the
    coupled inertia (an M-orthogonal projection: it never adds kinetic energy when the bounds
    admit q' = 0).  A bellows pushed out of bounds by its neighbours' impulses joins A and the
    solve is repeated (``iters`` times at most).  Nothing is done (one reduction) when every
    bellows is inside its bounds.  col_th: [N, N, B] (row i: (M^-1)_{theta L_i}); W: [N, N, B].

    ``branch_free``: always take the ``iters`` passes instead of stopping at the first pass
    with nothing out of bounds (no data-dependent branch, so ``torch.compile`` traces the whole
    step as one graph).  The result is the same: a pass with nothing out of bounds solves
    G mu = 0 with G the identity on the inactive rows, so mu = 0 exactly and nothing moves.
    """
    n = Ld.shape[0]
    act = None
    for _ in range(iters):
        dv = Ld.clamp(v_lo, v_hi) - Ld
        new = dv != 0
        if not branch_free and not bool(new.any()):
            break
        act = new if act is None else act | new
        a = act.to(Ld.dtype)
        G = W * (a.unsqueeze(0) * a.unsqueeze(1))
        G = G + torch.diag_embed((1.0 - a).t()).permute(1, 2, 0)
        mu = _solve_spd(G, dv * a)
        for i in range(n):
            thd = torch.addcmul(thd, col_th[i], mu[i])
            Ld = torch.addcmul(Ld, W[i], mu[i])
    return thd, Ld


def _solve_spd(G: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
    """Solve G x = r for batch-last SPD G [n, n, B], r [n, B] (Gauss-Jordan, no pivoting)."""
    n = G.shape[0]
    rows = list(torch.cat([G, r.unsqueeze(1)], 1).unbind(0))  # n x [n + 1, B]
    for k in range(n):
        piv = rows[k] / rows[k][k]
        for i in range(n):
            if i != k:
                rows[i] = torch.addcmul(rows[i], piv, rows[i][k], value=-1.0)
        rows[k] = piv
    return torch.stack([row[n] for row in rows])


def _check_inputs(p: ArmParams, x: torch.Tensor, u: torch.Tensor):
    if not isinstance(x, torch.Tensor) or not isinstance(u, torch.Tensor):
        raise TypeError(f"x and u must be torch tensors, got {type(x).__name__}, {type(u).__name__}")
    if x.dim() < 1 or x.shape[-1] != p.nx:
        raise ValueError(f"x has shape {tuple(x.shape)}; expected [..., 6N] = [..., {p.nx}] for N = {p.n}")
    if u.dim() < 1 or u.shape[-1] != p.nq:
        raise ValueError(f"u has shape {tuple(u.shape)}; expected [..., 2N] = [..., {p.nq}] for N = {p.n}")
    try:
        return torch.broadcast_shapes(x.shape[:-1], u.shape[:-1])
    except RuntimeError:
        raise ValueError(f"x batch shape {tuple(x.shape[:-1])} and u batch shape "
                         f"{tuple(u.shape[:-1])} do not broadcast") from None


def step(p: ArmParams, x: torch.Tensor, u: torch.Tensor, dt: float | None = None,
         substeps: int | None = None, rigid_every: int | None = None) -> torch.Tensor:
    """Advance the plant by ``dt`` (default p.dt = 5 ms) with the input held.

    x: [..., 6N], u: [..., 2N] (leading shapes broadcast) -> x': [..., 6N], dtype/device of x.
    The input is saturated as the actuators saturate (|tau| <= tau_max, |mdot| <= mdot_max, no
    venting below atmosphere).  ``substeps``/``rigid_every`` override the parameter set's
    validated values (studies only).
    """
    batch = _check_inputs(p, x, u)
    dt = p.dt if dt is None else float(dt)
    k = p.substeps if substeps is None else int(substeps)
    every = p.rigid_every if rigid_every is None else int(rigid_every)
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt={dt!r} must be a finite positive number of seconds")
    if k < 1 or every < 1:
        raise ValueError(f"substeps={k} and rigid_every={every} must be positive integers")
    xf = x.expand(*batch, p.nx).reshape(-1, p.nx)
    uf = u.to(x.dtype).expand(*batch, p.nq).reshape(-1, p.nq)
    B = xf.shape[0]
    workers = min(torch.get_num_threads(), B // PARALLEL_MIN_CHUNK)
    if workers > 1 and xf.device.type == "cpu":
        # every batch column is integrated independently (bitwise), so the batch can be split
        # over threads: torch releases the GIL inside its ops, and ops on [3, B] tensors are
        # too small for torch's own intra-op parallelism
        chunks = zip(xf.tensor_split(workers), uf.tensor_split(workers))
        parts = list(_pool(workers).map(lambda xu: _step_flat(p, xu[0], xu[1], dt, k, every), chunks))
        out = torch.cat(parts)
    else:
        out = _step_flat(p, xf, uf, dt, k, every)
    return out.reshape(*batch, p.nx)


PARALLEL_MIN_CHUNK = 1024  # batch columns per thread below which step() stays on one thread
_POOLS: dict = {}


def _pool(workers: int) -> ThreadPoolExecutor:
    pool = _POOLS.get(workers)
    if pool is None:
        pool = _POOLS[workers] = ThreadPoolExecutor(max_workers=workers,
                                                    thread_name_prefix="hybridrl-step")
    return pool


def _step_flat(p: ArmParams, xf: torch.Tensor, uf: torch.Tensor, dt: float, k: int,
               every: int) -> torch.Tensor:
    """``step`` on flat inputs xf: [B, 6N], uf: [B, 2N] -> [B, 6N] (contiguous)."""
    h = dt / k
    K = _consts(p, xf.dtype, xf.device, h)
    return _step_core(p, K, _chain_constants(p), xf, uf, h, k, every, branch_free=False)


def _step_core(p: ArmParams, K, segs, xf: torch.Tensor, uf: torch.Tensor, h: float, k: int,
               every: int, branch_free: bool, block=None, finish=None) -> torch.Tensor:
    """The substep loop of ``step`` with its constants given (K: ``_consts``; segs:
    ``dynamics._chain_constants``): k substeps of h in blocks of ``every`` substeps, one
    refresh of the rigid-body terms per block.  ``block``/``finish``: the (compiled) versions
    of ``_block``/``_finish`` to call; ``branch_free`` as in ``_stop_impulses``.
    """
    block = _block if block is None else block
    finish = _finish if finish is None else finish
    n = p.n
    s = xf.t().reshape(n, 6, -1)  # [N, 6, B] view
    th, thd, L, Ld, P, z = (s[:, i].contiguous() for i in range(6))
    ut = uf.t()
    tau, mdot = ut[0::2].contiguous(), ut[1::2].contiguous()
    state = _prepare(p, K, th, thd, L, Ld, P, z, tau, mdot)
    col_th = W = None
    done = 0
    while done < k:
        m = min(every, k - done)
        state, col_th, W = block(p, K, segs, h, m, branch_free, state)
        done += m
    return finish(p, K, branch_free, state, col_th, W)


def _prepare(p: ArmParams, K, th, thd, L, Ld, P, z, tau, mdot):
    """The loop's carried state from the step's state and input (all [N, B]).

    An incoming length outside the extension box (a state set from outside, e.g. a kick) is
    projected onto it before the first substep: beyond it eq. (1) stiffens without bound.  The
    input is saturated as the actuators saturate (venting only while P > 0 gauge, in ``_block``).
    """
    L = L.clamp(p.L_min, p.L_max)
    tau = tau.clamp(-p.tau_max, p.tau_max)
    mdot = mdot.clamp(-p.mdot_max, p.mdot_max)
    m_in, m_out = mdot.clamp_min(0.0), mdot.clamp_max(0.0)
    phi, dphi = _geometry(p, L, K)
    logV = torch.log(torch.addcmul(K.V_dead, L, K.area))
    return (th, thd, L, Ld, P, z, phi, dphi, logV, tau, m_in, m_out)


def _block(p: ArmParams, K, segs, h: float, m: int, branch_free: bool, state):
    """One refresh of the rigid-body terms, then ``m`` substeps of h (the multirate scheme of
    the module docstring).  state: the tuple of ``_prepare`` -> (state, col_th [N, N, B],
    W [N, N, B]) with col_th[i] = (M^-1)_{theta, L_i} and W = (M^-1)_LL of this block.
    """
    th, thd, L, Ld, P, z, phi, dphi, logV, tau, m_in, m_out = state
    n = p.n
    flow_gain = h * p.kappa * p.RgT
    M, b = rigid_terms_soa(p, th, L, thd, Ld, order="split", segs=segs)
    Minv = _inverse_spd(M)
    Mrows = Minv.unbind(0)  # row i = column i (symmetric)
    col_th = Minv[n:, :n]  # d theta' per unit impulse on L_i
    W = Minv[n:, n:]  # (M^-1)_LL: d L' per unit impulse on L_i
    c_th, c_L = tau - b[:n], -b[n:]
    for _ in range(m):
        F = ((phi - K.phi0) * K.a_phi + z * K.a_z) * dphi  # eq. (2) through dphi/dL
        rhs_th = torch.addcmul(c_th, K.d_th, thd, value=-1.0)
        rhs_L = torch.addcmul(torch.addcmul(c_L, P, K.area) - F, Ld, K.damp_L, value=-1.0)
        rhs = torch.cat([rhs_th, rhs_L]).unbind(0)
        acc = Mrows[0] * rhs[0]
        for i in range(1, 2 * n):
            acc = torch.addcmul(acc, Mrows[i], rhs[i])
        thd = torch.add(thd, acc[:n], alpha=h)
        Ld = torch.add(Ld, acc[n:], alpha=h)
        # end stops: where L' would carry a bellows past a stop within this substep, an
        # inelastic impulse on its L coordinate lands it exactly on the stop (below)
        v_hi = (K.L_max - L) * K.inv_h
        v_lo = (K.L_min - L) * K.inv_h
        thd, Ld = _stop_impulses(thd, Ld, v_lo, v_hi, col_th, W, branch_free=branch_free)
        th = torch.add(th, thd, alpha=h)
        L_new, Ld = clip_box(p, torch.add(L, Ld, alpha=h), Ld)
        phi_new, dphi = _geometry(p, L_new, K)
        # eq. (4): adiabatic volume term exactly, valve flow by Euler (venting cut at P <= 0)
        V_new = torch.addcmul(K.V_dead, L_new, K.area)
        logV_new = torch.log(V_new)
        Pabs = (P + K.P_atm) * torch.exp((logV - logV_new) * K.kappa)
        flow = m_in + m_out * torch.sign(P).clamp_min(0.0)
        P = torch.addcdiv(Pabs, flow, V_new, value=flow_gain).clamp_min(0.0) - K.P_atm
        z = _bouc_wen(p.beta_bw, z, phi_new - phi, K.one)  # eq. (3), exact
        L, phi, logV = L_new, phi_new, logV_new
    return (th, thd, L, Ld, P, z, phi, dphi, logV, tau, m_in, m_out), col_th, W


def _finish(p: ArmParams, K, branch_free: bool, state, col_th, W) -> torch.Tensor:
    """The step's state [B, 6N] from the loop's: a bellows that landed on a stop in the last
    substep has its velocity into the stop removed."""
    th, thd, L, Ld, P, z = state[:6]
    v_hi = (K.L_max_in - L).clamp_min(0.0) * K.big  # 0 on the stop, +huge inside
    v_lo = (K.L_min_in - L).clamp_max(0.0) * K.big
    thd, Ld = _stop_impulses(thd, Ld, v_lo, v_hi, col_th, W, branch_free=branch_free)
    out = torch.stack([th, thd, L, Ld, P, z], 1)  # [N, 6, B]
    return out.reshape(p.nx, -1).t().contiguous()


# ----------------------------------------------------------------------------------------------
# The compiled step
# ----------------------------------------------------------------------------------------------
class CompiledStep:
    """``step(p, x, u)`` (default dt, substeps, rigid_every) through ``torch.compile``.

    Same scheme and arithmetic as ``step``; inductor fuses each block of ``_block`` (one rigid
    refresh and its ``rigid_every`` substeps) into one C++ loop over the batch, several times the
    eager step at batch 4096 (the ratio per CPU: ``scripts/bench_env.py``, ``docs/results.md``
    section 1).
    The end-stop passes are taken without the eager early exit (``_stop_impulses(branch_free=
    True)``, the same result) so that each block is one graph.  Results agree with ``step`` to
    float32 round-off of the fused arithmetic (relative 1e-5 on the pressures, tested).

    The first call for a batch size and dtype compiles (tens of seconds; inductor's on-disk
    cache makes later processes faster); each batch size compiles once (static shapes, the
    fastest code).  Inductor generates OpenMP loops for ``torch.get_num_threads()`` threads at
    compile time.  x: [B, 6N], u: [B, 2N] -> x': [B, 6N] (flat batches only; ``step`` for any
    leading shape).
    """

    def __init__(self, p: ArmParams):
        self.p = p
        self.h = p.dt / p.substeps
        self._segs = _chain_constants(p)
        self._fns: dict = {}

    def _compiled(self, dtype, device):
        key = (dtype, device)
        fns = self._fns.get(key)
        if fns is None:
            # p, K and segs are immutable for this object (a frozen dataclass, a cached
            # namespace, cached floats): dropping dynamo's guards on them saves ~0.2 ms per
            # call of a block; the guards on the tensors' shapes and the block length stay
            def keep(entries):
                return [not e.name.startswith(("L['p']", "L['K']", "L['segs']")) for e in entries]
            opts = dict(dynamic=False, fullgraph=True, options={"guard_filter_fn": keep})
            fns = self._fns[key] = (_consts(self.p, dtype, device, self.h),
                                    torch.compile(_block, **opts), torch.compile(_finish, **opts))
        return fns

    def __call__(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        p = self.p
        if x.dim() != 2 or u.dim() != 2 or x.shape[0] != u.shape[0]:
            raise ValueError(f"CompiledStep takes flat batches x [B, {p.nx}], u [B, {p.nq}]; "
                             f"got {tuple(x.shape)}, {tuple(u.shape)}")
        _check_inputs(p, x, u)
        K, block, finish = self._compiled(x.dtype, x.device)
        return _step_core(p, K, self._segs, x.contiguous(), u.to(x.dtype).contiguous(), self.h,
                          p.substeps, p.rigid_every, True, block, finish)


@lru_cache(maxsize=32)
def compiled_step(p: ArmParams) -> CompiledStep:
    """The ``CompiledStep`` of ``p`` (one per parameter set, so compiled code is shared)."""
    return CompiledStep(p)
