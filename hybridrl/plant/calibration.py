"""The calibration figures of the paper's model section, computed from the model.

Every function here takes an ``ArmParams`` and returns what the model gives; nothing is typed
in.  ``scripts/model_report.py`` prints them, ``tests/test_calibration.py`` checks them, and
``calibrate`` solves for the free parameters (see ``docs/model.md`` for the table).

Definitions (the paper leaves them open; these are ours):

* **home**: theta = 0, L = L_rest for every segment, the holding pressures, z = 0, at rest
  (``home_configuration``, ``linearize.equilibrium_state``).
* **hysteresis loss** (eqs. 2-3): a quasi-static cycle of the bellows length between
  ``HYSTERESIS_WINDOW`` = (L_rest, L_w) (extension by pressure from the crease's rest length and
  back), repeated until periodic; loss = loop area / loading work, where the loading work is
  the work done on the crease, int F_elastic dL, on the extending branch and the loop area
  is that minus the work the crease returns on the retracting branch.
* **bellows mode**: among the eigenvalues of the full linearization at home, the oscillatory
  modes whose kinetic energy lies mostly (> 50 %) in the bellows coordinates; of those, the one
  with the smallest damping ratio (the lightly damped one).  Reported as |Im lambda| / 2 pi.
* **fastest mode**: max |lambda| of the full linearization at home.
* **inertial coupling**: r_ij = |M_ij| / sqrt(M_ii M_jj) on collision-free configurations
  drawn uniformly in the joint box of ``joint_limits`` (margin 0) and the L box.  Block medians
  are pooled over configurations with the block's diagonal counted (the reading of DESIGN.md);
  block minima are over off-diagonal entries.  The per-joint mean of joint i is the mean of
  r_ij over the 2N - 1 off-diagonal entries of joint i's row and over configurations.
* **holding pressure**: P_0 = (G_L(q) + F_elastic(L, z = 0)) / A of ``holding_inputs``.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from . import kresling
from .dynamics import mass_matrix
from ..layouts import StateLayout
from .kinematics import collision_report, joint_limits
from .linearize import equilibrium_state, holding_inputs, linearize_full
from .params import ArmParams

# The paper's figures (coupled-hybrid-arm.tex, section "Coupled State-Space Model" and RQ2).
PAPER = {
    "hysteresis_loss": 0.0495,
    "dPdot_dLdot_Pa_per_m": -1.4e6,
    "dPdot_dP_at_rest": 0.0,
    "bellows_mode_hz": 14.35,
    "fastest_mode_rad_s": 430.0,
    "coupling_bellows_bellows_median": 0.708,
    "coupling_bellows_bellows_min": 0.487,
    "coupling_joint_joint_median": 0.535,
    "coupling_cross_class_median": 0.111,
    "coupling_yaw_joint_mean": 0.523,
    "coupling_pitch_joint_mean": 0.062,
    "worst_case_holding_pressure_kpa": 158.6,
}

# Hysteresis cycling window (m): from the crease rest length to L_w and back, quasi-static.
# L_w is the free choice the paper calls window-dependent; it was solved once for the paper's
# 4.95 % with alpha = 0.985, beta = 50, n = 1 (``solve_hysteresis_window``) and rounded.
HYSTERESIS_WINDOW = (0.060, 0.0748)


# ---------------------------------------------------------------------------------------------
# home configuration and its linearization
# ---------------------------------------------------------------------------------------------
def home_configuration(p: ArmParams, dtype=torch.float64) -> torch.Tensor:
    """q_home [2N]: theta = 0, L = L_rest."""
    q = torch.zeros(p.nq, dtype=dtype)
    q[1::2] = p.L_rest
    return q


def home_linearization(p: ArmParams):
    """(A [6N, 6N], B [6N, 2N], x* [6N], u* [2N]) of the full model at home (float64)."""
    x, u = equilibrium_state(p, home_configuration(p))
    A, B = linearize_full(p, x, u)
    return A, B, x, u


def chamber_slopes(p: ArmParams) -> dict:
    """eq. (4) slopes at home from ``linearize_full``: dP'/dL' and dP'/dP per bellows (lists)."""
    A, _, _, _ = home_linearization(p)
    lay = StateLayout(p.n)
    iP, iLd = lay.P, lay.L_dot
    return {
        "dPdot_dLdot": [A[a, b].item() for a, b in zip(iP, iLd)],
        "dPdot_dP": [A[a, a].item() for a in iP],
    }


def modes(p: ArmParams) -> list:
    """Eigen-modes of the full linearization at home, sorted by |lambda|.

    Each entry: dict(lam=complex, freq_hz=|Im|/2pi, zeta=-Re/|lambda|, bellows_share), where
    bellows_share = v_L^H M_LL v_L / v^H M v is the share of the mode's kinetic energy in the
    bellows block of M (v: the eigenvector's velocity components in q order, v_L: its L'
    entries; it can exceed 1 slightly when the cross terms with the joints are negative).
    """
    A, _, x, _ = home_linearization(p)
    lam, V = np.linalg.eig(A.numpy())
    M = mass_matrix(p, home_configuration(p)).numpy()
    iqd = StateLayout(p.n).qd  # q order: theta_i', L_i'
    isL = np.array([k % 2 == 1 for k in range(p.nq)])
    out = []
    for k in np.argsort(np.abs(lam)):
        v = V[iqd, k]
        T = np.real(np.conj(v) @ M @ v)
        vb = np.where(isL, v, 0)
        Tb = np.real(np.conj(vb) @ M @ vb)
        share = float(Tb / T) if T > 1e-300 else 0.0
        mag = abs(lam[k])
        out.append(dict(lam=complex(lam[k]), freq_hz=abs(lam[k].imag) / (2 * math.pi),
                        zeta=float(-lam[k].real / mag) if mag > 0 else 0.0,
                        bellows_share=share))
    return out


def bellows_mode(p: ArmParams) -> dict:
    """The lightly damped bellows mode at home (see module docstring for the rule)."""
    cands = [m for m in modes(p) if abs(m["lam"].imag) > 1e-6 and m["bellows_share"] > 0.5]
    if not cands:
        raise RuntimeError("no oscillatory bellows-dominated mode at home")
    return min(cands, key=lambda m: m["zeta"])


def fastest_mode_rad_s(p: ArmParams) -> float:
    """max |lambda| of the full linearization at home (rad/s)."""
    return max(abs(m["lam"]) for m in modes(p))


# ---------------------------------------------------------------------------------------------
# hysteresis loop (eqs. 1-3)
# ---------------------------------------------------------------------------------------------
def hysteresis_loop(p: ArmParams, window=None, cycles: int = 3, n_pts: int = 4000):
    """Quasi-static L cycle lo -> hi -> lo (``cycles`` times) with the exact Bouc-Wen update.

    Returns (L [cycles, 2, n_pts], F [cycles, 2, n_pts]) in m and N: branch 0 extends, 1 retracts.
    F is the crease force F_elastic(L, z) of eq. (5).
    """
    lo, hi = HYSTERESIS_WINDOW if window is None else window
    up = torch.linspace(lo, hi, n_pts, dtype=torch.float64)
    z = torch.zeros((), dtype=torch.float64)
    Ls, Fs = [], []
    for _ in range(cycles):
        for path in (up, up.flip(0)):
            # Along a monotone branch the exact update of the total increment equals the
            # composition of the per-step updates (rate independence), so one vectorized call
            # gives z at every point of the branch.
            phi = kresling.phi_of_length(p, path)
            zb = kresling.bouc_wen_update(p, z.expand(n_pts), phi - phi[0])
            zb = torch.cat([z.reshape(1), zb[1:]])  # the branch starts where the last ended
            z = zb[-1]
            Ls.append(path)
            Fs.append(kresling.crease_force(p, path, zb))
    L = torch.stack(Ls).reshape(cycles, 2, n_pts)
    F = torch.stack(Fs).reshape(cycles, 2, n_pts)
    return L, F


def hysteresis_loss(p: ArmParams, window=None) -> float:
    """Loop area / loading work on the last (periodic) cycle of ``hysteresis_loop``."""
    L, F = hysteresis_loop(p, window)
    w_load = torch.trapezoid(F[-1, 0], L[-1, 0]).item()
    w_back = -torch.trapezoid(F[-1, 1], L[-1, 1]).item()
    return (w_load - w_back) / w_load


def solve_hysteresis_window(p: ArmParams, target: float = PAPER["hysteresis_loss"],
                            lo: float | None = None) -> float:
    """Upper end L_w (m) of the window (lo, L_w) whose loss equals ``target`` (brentq).

    The loss falls monotonically as the window widens (the loop area grows like the stroke, the
    loading work like its square), so the root is unique on (lo, L_max].
    """
    from scipy.optimize import brentq

    lo = p.L_rest if lo is None else lo
    f = lambda hi: hysteresis_loss(p, (lo, hi)) - target  # noqa: E731
    a, b = lo + 1e-3, p.L_max
    if f(a) * f(b) > 0:
        raise ValueError(f"loss {target} is not reached by any window ({lo}, L_w <= {p.L_max})")
    return brentq(f, a, b, xtol=1e-7)


# ---------------------------------------------------------------------------------------------
# configurations, inertial coupling and holding pressures
# ---------------------------------------------------------------------------------------------
def sample_configurations(p: ArmParams, n: int, generator: torch.Generator | None = None,
                          L_lo: float | None = None) -> torch.Tensor:
    """n collision-free configurations q [n, 2N] (float64): theta uniform in ``joint_limits``
    (margin 0), L uniform in [L_lo, L_max] (L_lo defaults to L_min), colliding draws rejected."""
    lo, hi = joint_limits(p)
    L_lo = p.L_min if L_lo is None else L_lo
    qlo = torch.tensor([v for a in zip(lo, [L_lo] * p.n) for v in a], dtype=torch.float64)
    qhi = torch.tensor([v for a in zip(hi, [p.L_max] * p.n) for v in a], dtype=torch.float64)
    out, have = [], 0
    while have < n:
        u = torch.rand(2 * (n - have) + 16, p.nq, dtype=torch.float64, generator=generator)
        q = qlo + (qhi - qlo) * u
        adj, non = collision_report(p, q)
        q = q[~(adj | non)]
        out.append(q)
        have += q.shape[0]
    return torch.cat(out)[:n]


def normalized_mass_matrix(p: ArmParams, q: torch.Tensor) -> torch.Tensor:
    """|M_ij| / sqrt(M_ii M_jj).  q: [..., 2N] -> [..., 2N, 2N]."""
    M = mass_matrix(p, q)
    d = torch.diagonal(M, dim1=-2, dim2=-1).sqrt()
    r = M.abs() / (d.unsqueeze(-1) * d.unsqueeze(-2))
    eye = torch.eye(M.shape[-1], dtype=torch.bool, device=M.device)
    return torch.where(eye, torch.ones_like(r), r)  # exactly 1, not 1 - round-off


def coupling_stats(p: ArmParams, r: torch.Tensor) -> dict:
    """Block statistics of normalized mass matrices r [S, 2N, 2N] (see module docstring).

    Medians pool every entry of the block over the S configurations, the diagonal counted (for
    the joint-joint and bellows-bellows blocks); ``*_median_offdiag`` pool the off-diagonal
    entries only; ``*_min`` is over off-diagonal entries.  Per-joint means: mean over the joint's
    row of r without its diagonal entry, over configurations.
    """
    n = p.n
    jt, bl = list(range(0, 2 * n, 2)), list(range(1, 2 * n, 2))
    off = ~torch.eye(n, dtype=torch.bool)
    JJ, BB = r[:, jt][:, :, jt], r[:, bl][:, :, bl]
    X = r[:, jt][:, :, bl]
    out = {
        "coupling_bellows_bellows_median": BB.median().item() if n > 1 else float("nan"),
        "coupling_bellows_bellows_min": BB[:, off].min().item() if n > 1 else float("nan"),
        "coupling_bellows_bellows_median_offdiag": BB[:, off].median().item() if n > 1 else float("nan"),
        "coupling_joint_joint_median": JJ.median().item() if n > 1 else float("nan"),
        "coupling_joint_joint_median_offdiag": JJ[:, off].median().item() if n > 1 else float("nan"),
        "coupling_cross_class_median": X.median().item(),
    }
    rowoff = ~torch.eye(2 * n, dtype=torch.bool)
    means = [(r[:, 2 * i][:, rowoff[2 * i]]).mean().item() for i in range(n)]
    yaw = [means[i] for i in range(n) if not p.is_pitch(i)]
    pitch = [means[i] for i in range(n) if p.is_pitch(i)]
    out["coupling_joint_row_means"] = means
    out["coupling_yaw_joint_mean"] = float(np.mean(yaw))
    out["coupling_pitch_joint_mean"] = float(np.mean(pitch)) if pitch else float("nan")
    return out


def holding_pressures(p: ArmParams, q: torch.Tensor) -> torch.Tensor:
    """P_0 [..., N] (Pa gauge) holding q at rest with z = 0 (``holding_inputs``)."""
    return holding_inputs(p, q)[1]


def worst_case_holding_pressure(p: ArmParams) -> dict:
    """Supremum over the workspace of the holding pressure, max_i P_0,i (Pa).

    P_0,i = (G_L,i(q) + F_elastic(L_i)) / A.  G_L,i = g m_i (e_i . e_z), with m_i the mass the
    bellows carries, depends on q only through the axis direction e_i (at most +1, reached at
    theta = 0 in the box) and F_elastic only on L_i (largest at L_max, where the Kresling
    stroke-end hardening of dphi/dL peaks): the supremum is bellows i at L_max pointing up.
    Returns dict(P=the supremum in Pa, bellows=the 0-based index of the bellows attaining it).
    """
    q = home_configuration(p)
    best, arg = -math.inf, -1
    for i in range(p.n):
        qi = q.clone()
        qi[2 * i + 1] = p.L_max
        P = holding_pressures(p, qi)[i].item()
        if P > best:
            best, arg = P, i
    return {"P": best, "bellows": arg}


def max_holdable_extension(p: ArmParams, q: torch.Tensor, i: int, P_lim: float) -> float:
    """Longest L_i (m) in [L_rest, L_max] whose holding pressure, the rest of q fixed, is at most
    P_lim (Pa).  Bisection on P_0,i(L_i), which rises monotonically above the rest length."""
    def P_at(L):
        qq = q.clone()
        qq[2 * i + 1] = L
        return holding_pressures(p, qq)[i].item()

    lo, hi = p.L_rest, p.L_max
    if P_at(hi) <= P_lim:
        return hi
    if P_at(lo) > P_lim:
        return float("nan")
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if P_at(mid) <= P_lim else (lo, mid)
    return lo


# ---------------------------------------------------------------------------------------------
# calibration: solving for the free parameters
# ---------------------------------------------------------------------------------------------
# Design targets that are not paper figures but follow from how the paper uses the model
# (docs/model.md): the highest IK extension cap, 78.5 mm, is the longest extension the base
# bellows holds at home within the environments' effective pressure cap 0.8 P_max.
HOLD_TARGET = {"L": 0.0785, "fraction_of_P_max": 0.8}


def solve_dead_volume(p: ArmParams, target: float = PAPER["dPdot_dLdot_Pa_per_m"]) -> float:
    """V_dead (m^3) giving mean_i dP_i'/dL_i' = target at home (eq. 4, closed form).

    dP'/dL' = -kappa (P_0 + P_atm) A / (V_dead + A L_rest), averaged over the N bellows.
    """
    P0 = holding_pressures(p, home_configuration(p))
    return p.kappa * p.area * (P0.mean().item() + p.P_atm) / (-target) - p.area * p.L_rest


def solve_crease(p: ArmParams, worst: float = PAPER["worst_case_holding_pressure_kpa"] * 1e3,
                 hold=HOLD_TARGET) -> tuple:
    """(K_phi, b_crease) with worst-case holding pressure ``worst`` (Pa) and P_0 of the base
    bellows at home equal to hold["fraction_of_P_max"] P_max at L = hold["L"].

    Both are bellows-1 holding pressures at home (``worst_case_holding_pressure``), linear in
    K_phi for a given b: K_phi is eliminated with the first equation and b found by brentq.
    """
    from scipy.optimize import brentq

    def K_for(b):
        pb = p.replace(b_crease=b)
        q = home_configuration(pb)
        q[1] = pb.L_max
        Pg = holding_pressures(pb.replace(K_phi=1e-12), q)[0].item()  # gravity part
        Pk = holding_pressures(pb.replace(K_phi=1.0), q)[0].item() - Pg  # per unit K_phi
        return (worst - Pg) / Pk

    def f(b):
        pb = p.replace(b_crease=b, K_phi=K_for(b))
        q = home_configuration(pb)
        q[1] = hold["L"]
        return holding_pressures(pb, q)[0].item() - hold["fraction_of_P_max"] * pb.P_max

    lo = p.L_max + 1e-7
    b = brentq(f, lo, p.L_max + 0.0015, xtol=1e-10)
    return K_for(b), b


def solve_b_crease(p: ArmParams, worst: float = PAPER["worst_case_holding_pressure_kpa"] * 1e3
                   ) -> float:
    """b_crease (m) giving the worst-case holding pressure ``worst`` (Pa) for the given K_phi.

    The supremum is the base bellows at L_max pointing up (``worst_case_holding_pressure``);
    its crease force grows without bound as b -> L_max+ (dphi/dL ~ 1/sin(phi), the stroke-end
    hardening of eq. 1), and falls as b moves away, so the root is unique.  The upper bracket
    keeps L_min inside the geometry's reach, sqrt(b^2 - 4 R^2) < L_min.
    """
    from scipy.optimize import brentq

    def f(b):
        return worst_case_holding_pressure(p.replace(b_crease=b))["P"] - worst

    hi = min(p.L_max + 0.005, math.sqrt(p.L_min**2 + 4 * p.R_plate**2) - 1e-6)
    return brentq(f, p.L_max + 1e-8, hi, xtol=1e-11)


# Calibration of the masses and K_phi (``calibrate``): residual weights and the mass prior.
CAL_WEIGHTS = {"bellows_mode_hz": 10.0, "fastest_mode_rad_s": 10.0,
               "coupling_bellows_bellows_median": 1.0, "coupling_joint_joint_median": 1.0,
               "mass_prior": 0.1}
MASS_PRIOR = {"m_motor": 0.2, "m_ee": 0.15}  # kg: a 5 N m servo with bracket; a small gripper


def _with_masses(p: ArmParams, K_phi, m_motor, m_ee) -> ArmParams:
    """Set K_phi and the masses (motor masses repeat yaw/pitch-wise beyond N = 3), then solve
    b_crease (worst-case holding pressure) and V_dead (dP'/dL'), which depend on them."""
    m0, m1, m2 = (float(v) for v in m_motor)
    q = p.replace(K_phi=float(K_phi), m_motor=(m0, m1, m2, m1, m2), m_ee=float(m_ee))
    q = q.replace(b_crease=solve_b_crease(q))
    return q.replace(V_dead=solve_dead_volume(q))


def calibrate(p: ArmParams, n_configs: int = 800, seed: int = 0, x0=None) -> tuple:
    """Solve the free parameters of the N = 3 arm for the paper's figures.

    Unknowns: K_phi and the masses m_motor[0:3], m_ee (log-parametrised, bounded); for each
    trial b_crease and V_dead are solved exactly (``solve_b_crease``, ``solve_dead_volume``).
    Residuals (``CAL_WEIGHTS``): the bellows mode (14.35 Hz) and the fastest mode (430 rad/s),
    relative; the bellows-bellows (0.708) and joint-joint (0.535) coupling medians on
    ``n_configs`` fixed configurations, absolute; and a weak log-prior pulling each mass toward
    ``MASS_PRIOR`` (the two modes and two medians leave one direction of the five unknowns
    free).  scipy.optimize.least_squares.  Returns (ArmParams, result).
    """
    from scipy.optimize import least_squares

    if p.n != 3:
        raise ValueError(f"calibrate works on the paper's N = 3 arm, got n={p.n}")
    g = torch.Generator().manual_seed(seed)
    Q = sample_configurations(p, n_configs, g)
    prior = np.log([MASS_PRIOR["m_motor"]] * 3 + [MASS_PRIOR["m_ee"]])
    w = CAL_WEIGHTS

    def unpack(x):
        v = np.exp(x)
        return _with_masses(p, v[0], v[1:4], v[4])

    def residuals(x):
        pp = unpack(x)
        st = coupling_stats(pp, normalized_mass_matrix(pp, Q))
        r = [w["bellows_mode_hz"] * (bellows_mode(pp)["freq_hz"] / PAPER["bellows_mode_hz"] - 1),
             w["fastest_mode_rad_s"] * (fastest_mode_rad_s(pp) / PAPER["fastest_mode_rad_s"] - 1),
             w["coupling_bellows_bellows_median"] * (st["coupling_bellows_bellows_median"]
                                                     - PAPER["coupling_bellows_bellows_median"]),
             w["coupling_joint_joint_median"] * (st["coupling_joint_joint_median"]
                                                 - PAPER["coupling_joint_joint_median"])]
        return np.array(r + list(w["mass_prior"] * (x[1:] - prior)))

    if x0 is None:
        x0 = np.log([p.K_phi, *p.m_motor[:3], p.m_ee])
    lo = np.log([0.01, 0.05, 0.05, 0.05, 0.02])
    hi = np.log([5.0, 1.0, 1.0, 1.0, 1.0])
    res = least_squares(residuals, np.clip(x0, lo + 1e-9, hi - 1e-9), bounds=(lo, hi),
                        diff_step=1e-3)
    return unpack(res.x), res


# ---------------------------------------------------------------------------------------------
# all figures
# ---------------------------------------------------------------------------------------------
def bent_postures(p: ArmParams) -> dict:
    """Named postures for the holdable-extension report: q [2N] at L_rest.

    home: straight up; bent_<k>: every pitch joint at k rad (0.8, 1.2 and, when inside the joint
    box, 1.6), yaw joints at 0.
    """
    out = {"home": home_configuration(p)}
    lo, hi = joint_limits(p)
    for k in (0.8, 1.2, 1.6):
        q = home_configuration(p)
        ok = True
        for i in range(p.n):
            if p.is_pitch(i):
                ok = ok and k < hi[i]
                q[2 * i] = k
        if ok and p.n > 1:
            out[f"bent_{k}"] = q
    return out


def holding_figures(p: ArmParams, q: torch.Tensor, q_above: torch.Tensor | None = None,
                    fraction: float = 0.8) -> dict:
    """Holding-pressure figures: the worst case, medians over the configurations q [S, 2N]
    (and over q_above [S', 2N], drawn with lengths above rest as the goals are), and the
    longest extension each bellows holds within ``fraction`` P_max in ``bent_postures``."""
    wc = worst_case_holding_pressure(p)
    P = holding_pressures(p, q)
    out = {
        "worst_case_holding_pressure_kpa": wc["P"] / 1e3,
        "worst_case_bellows": wc["bellows"] + 1,
        "worst_sampled_holding_pressure_kpa": P.max().item() / 1e3,
        "median_holding_pressure_kpa": P.median().item() / 1e3,
        "median_max_holding_pressure_kpa": P.max(-1).values.median().item() / 1e3,
        "fraction_configs_holdable": (P.max(-1).values <= fraction * p.P_max).double().mean().item(),
        "hold_fraction_of_P_max": fraction,
        "max_holdable_extension_mm": {
            name: [1e3 * max_holdable_extension(p, qq, i, fraction * p.P_max) for i in range(p.n)]
            for name, qq in bent_postures(p).items()},
    }
    if q_above is not None:
        Pa = holding_pressures(p, q_above)
        out["median_holding_pressure_above_rest_kpa"] = Pa.median().item() / 1e3
        out["median_max_holding_pressure_above_rest_kpa"] = Pa.max(-1).values.median().item() / 1e3
        out["fraction_configs_above_rest_holdable"] = (
            (Pa.max(-1).values <= fraction * p.P_max).double().mean().item())
    return out


def modal_figures(p: ArmParams) -> dict:
    """Chamber slopes and modes at home."""
    sl = chamber_slopes(p)
    bm = bellows_mode(p)
    ms = modes(p)
    fast = max(ms, key=lambda m: abs(m["lam"]))
    return {
        "dPdot_dLdot_Pa_per_m": float(np.mean(sl["dPdot_dLdot"])),
        "dPdot_dLdot_per_bellows": sl["dPdot_dLdot"],
        "dPdot_dP_at_rest": max(abs(v) for v in sl["dPdot_dP"]),
        "bellows_mode_hz": bm["freq_hz"],
        "bellows_mode_zeta": bm["zeta"],
        "fastest_mode_rad_s": abs(fast["lam"]),
        "fastest_mode_bellows_share": fast["bellows_share"],
        "oscillatory_modes_hz": sorted({round(m["freq_hz"], 3) for m in ms if m["freq_hz"] > 1e-6}),
    }


def _sig(v: float, digits: int) -> float:
    return float(f"{v:.{digits - 1}e}")


def round_calibrated(p: ArmParams, digits: int = 3) -> ArmParams:
    """Round K_phi and the masses to ``digits`` significant figures, then re-solve b_crease
    and V_dead for the rounded values (kept to 6 figures: the worst case is steep in b)."""
    q = p.replace(K_phi=_sig(p.K_phi, digits), m_ee=_sig(p.m_ee, digits),
                  m_motor=tuple(_sig(v, digits) for v in p.m_motor))
    q = q.replace(b_crease=_sig(solve_b_crease(q), 6))
    return q.replace(V_dead=_sig(solve_dead_volume(q), 4))
