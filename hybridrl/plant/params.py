"""Physical parameters of the hybrid rigid-pneumatic chain.

Every field is SI (m, kg, s, rad, N, Pa gauge). ``ArmParams`` is a frozen dataclass so that a
parameter set can be hashed, logged and passed into batched torch functions without being
mutated. ``PROVENANCE`` records for each field where its value comes from: ``paper`` (stated in
``coupled-hybrid-arm.tex``), ``calibrated`` (fitted to a figure the paper states; see
``docs/model.md``) or ``assumed`` (a physically plausible choice, with the reason).

Layout of the chain (segment ``i``, 0-based in code, 1-based in the paper):

* revolute joint ``theta_i`` at the top plate of bellows ``i-1`` (the base for ``i = 0``); odd
  paper joints (1, 3, 5) are *yaw* joints turning about the segment's own axis (local z), even
  ones (2, 4) are *pitch* joints about local y and bend the chain;
* a rigid housing of length ``link_lengths[i]`` (motor and bracket, narrower than the bellows);
* a prismatic bellows coordinate ``L_i`` along the segment axis; its top plate carries the next
  joint.  The end effector sits on the last top plate at the offset ``ee_offset`` (local frame).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

N_MIN, N_MAX = 1, 5


def _seg(values: tuple, n: int) -> tuple:
    return tuple(float(v) for v in values[:n])


@dataclass(frozen=True)
class ArmParams:
    """Parameters of an N-segment arm (SI units; per-segment tuples have length ``n``)."""

    n: int
    # --- geometry ---------------------------------------------------------------------------
    link_lengths: tuple  # m, rigid housing length per segment (paper: 50, 40, 30 mm at N=3)
    ee_offset: tuple = (0.03, 0.0, 0.02)  # m, end-effector point in the last top-plate frame
    L_min: float = 0.054  # m, lower end of the extension box (paper)
    L_max: float = 0.079  # m, upper end of the extension box (paper)
    L_rest: float = 0.060  # m, crease-spring rest length (assumed)
    R_plate: float = 0.030  # m, Kresling plate circumradius, also the collision radius (assumed)
    b_crease: float = 0.0792432  # m, diagonal crease length b of eq. (1) (calibrated: 158.6 kPa)
    delta: float = 0.0  # rad, fabrication offset of eq. (1) (assumed: phi measured from h = b)
    # --- pneumatics (eq. 4) -----------------------------------------------------------------
    area: float = 2.338e-3  # m^2, piston area A_i = hexagonal plate area 3*sqrt(3)/2 R^2 (assumed)
    V_dead: float = 1.017e-4  # m^3, dead volume (calibrated to dPdot/dLdot = -1.4e6 Pa/m)
    kappa: float = 1.4  # -, polytropic exponent (assumed adiabatic air)
    RgT: float = 287.05 * 293.15  # J/kg, specific gas constant of air times 20 C
    P_atm: float = 101325.0  # Pa, atmospheric pressure
    # --- crease (eqs. 2-3) ------------------------------------------------------------------
    K_phi: float = 0.457  # N m/rad, crease torsional stiffness (calibrated: 14.35 Hz, 430 rad/s)
    alpha: float = 0.985  # -, elastic fraction (paper)
    beta_bw: float = 50.0  # -, Bouc-Wen beta (paper); gamma = beta, A = 2 beta
    n_bw: float = 1.0  # -, Bouc-Wen exponent (paper)
    # --- masses (lumped rigid bodies) --------------------------------------------------------
    m_motor: tuple = (0.200, 0.759, 0.0906, 0.759, 0.0906)  # kg, motor + bracket (calibrated)
    r_motor: float = 0.022  # m, radius of the motor/housing cylinder (assumed)
    m_plate: float = 0.020  # kg, each Kresling end plate (assumed, 3 mm PLA plate + fittings)
    m_wall: float = 0.010  # kg, folded bellows wall, half lumped into each plate (assumed)
    m_ee: float = 0.126  # kg, end effector / gripper (calibrated)
    r_ee: float = 0.015  # m, radius of the end effector modelled as a solid sphere (assumed)
    payload: float = 0.0  # kg, extra point mass at the end-effector point (perturbation)
    mass_scale: float = 1.0  # -, scales every mass and inertia of the plant (perturbation)
    # --- dissipation ------------------------------------------------------------------------
    damp_theta: tuple = (0.02, 0.02, 0.02, 0.02, 0.02)  # N m s/rad, joint viscous damping (assumed)
    damp_L: float = 4.0  # N s/m, bellows viscous damping (assumed: lightly damped mode, zeta ~ 2 %)
    # --- limits -----------------------------------------------------------------------------
    tau_max: float = 5.0  # N m (paper)
    P_max: float = 50e3  # Pa gauge (paper)
    mdot_max: float = 5e-3  # kg/s (paper: 5 g/s)
    g: float = 9.81  # m/s^2
    dt: float = 0.005  # s, control step (paper)
    substeps: int = 20  # -, integrator substeps per dt (convergence study, docs/integrator_study.md)
    rigid_every: int = 5  # -, substeps between refreshes of M and C q' + G (convergence study)

    def __post_init__(self):
        if not isinstance(self.n, int) or not (N_MIN <= self.n <= N_MAX):
            raise ValueError(f"n={self.n!r} is not supported; allowed: integers {N_MIN}..{N_MAX}")
        for name in ("link_lengths", "m_motor", "damp_theta"):
            v = getattr(self, name)
            if len(v) < self.n:
                raise ValueError(f"{name} has {len(v)} entries, needs at least n={self.n}")
            object.__setattr__(self, name, _seg(tuple(v), self.n))
        object.__setattr__(self, "ee_offset", tuple(float(v) for v in self.ee_offset))
        positive = ["L_min", "L_max", "L_rest", "R_plate", "b_crease", "area", "V_dead", "kappa",
                    "RgT", "P_atm", "K_phi", "beta_bw", "n_bw", "m_plate", "m_ee", "r_motor",
                    "r_ee", "tau_max", "P_max", "mdot_max", "dt", "mass_scale"]
        for name in positive:
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name}={v!r} must be a finite positive number")
        for name in ("m_wall", "payload", "damp_L", "g"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name}={v!r} must be finite and >= 0")
        for name in ("link_lengths", "m_motor", "damp_theta"):
            for v in getattr(self, name):
                if not (math.isfinite(v) and v >= 0):
                    raise ValueError(f"{name} entry {v!r} must be finite and >= 0")
        if not (0.0 < self.alpha <= 1.0):
            raise ValueError(f"alpha={self.alpha!r} must lie in (0, 1]")
        if not (self.L_min < self.L_rest < self.L_max):
            raise ValueError(
                f"need L_min < L_rest < L_max, got {self.L_min}, {self.L_rest}, {self.L_max}")
        # eq. (1): L(phi) spans [sqrt(b^2 - 4R^2), b]; the box must lie strictly inside it so that
        # dphi/dL stays bounded (paper, "Kresling geometry").
        h_min = math.sqrt(max(self.b_crease**2 - 4 * self.R_plate**2, 0.0))
        if not (h_min < self.L_min and self.L_max < self.b_crease):
            raise ValueError(
                f"L box [{self.L_min}, {self.L_max}] m lies outside the Kresling geometry's reach "
                f"({h_min:.5f}, {self.b_crease:.5f}) m set by b_crease and R_plate")
        if not isinstance(self.rigid_every, int) or self.rigid_every < 1:
            raise ValueError(f"rigid_every={self.rigid_every!r} must be a positive integer")
        if not isinstance(self.substeps, int) or self.substeps < 1:
            raise ValueError(f"substeps={self.substeps!r} must be a positive integer")

    # ----------------------------------------------------------------------------------------
    @property
    def nq(self) -> int:
        return 2 * self.n

    @property
    def nx(self) -> int:
        return 6 * self.n

    def is_pitch(self, i: int) -> bool:
        """Segment ``i`` (0-based) has a pitch joint (paper joints 2, 4, ...)."""
        return i % 2 == 1

    def replace(self, **changes) -> "ArmParams":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        """Plain dict of every field (tuples as lists), JSON-serialisable."""
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            out[f.name] = list(v) if isinstance(v, tuple) else v
        return out

    @classmethod
    def from_dict(cls, d: dict) -> "ArmParams":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown ArmParams fields {sorted(unknown)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


PROVENANCE = {
    "link_lengths": "paper (50, 40, 30 mm at N=3); 60/50 mm at N=2, 50 mm at N=1 assumed",
    "ee_offset": "assumed: gripper tool point off the last axis so the last yaw joint acts on position",
    "L_min": "paper", "L_max": "paper",
    "L_rest": "assumed: crease rest length inside the box, above L_min so gravity sag stays in it",
    "R_plate": "assumed: 30 mm plate, the smallest round value whose Kresling geometry spans the box",
    "b_crease": "calibrated: worst-case holding pressure 158.6 kPa (stroke-end hardening at L_max)",
    "delta": "assumed: 0, phi measured from the fully extended state h = b",
    "area": "assumed: hexagonal plate area 3*sqrt(3)/2*R^2",
    "V_dead": "calibrated: dPdot/dLdot = -1.4e6 Pa/m at home (mean over the bellows, closed form)",
    "kappa": "assumed: adiabatic air", "RgT": "physics: 287.05 J/(kg K) x 293.15 K",
    "P_atm": "physics",
    "K_phi": "calibrated (with m_motor, m_ee): 14.35 Hz bellows mode and 430 rad/s fastest mode "
             "at home, coupling medians 0.708/0.535 (hybridrl.plant.calibration.calibrate)",
    "alpha": "paper", "beta_bw": "paper", "n_bw": "paper",
    "m_motor": "calibrated (with K_phi, m_ee; weak prior 0.2 kg for a 5 N m servo + bracket)",
    "r_motor": "assumed: servo-sized housing cylinder",
    "m_plate": "assumed: 3 mm PLA hexagon (about 9 g) with fittings",
    "m_wall": "assumed: folded polymer-film wall",
    "m_ee": "calibrated (with K_phi, m_motor; weak prior 0.15 kg for a small gripper)",
    "r_ee": "assumed", "payload": "perturbation (0 nominal)", "mass_scale": "perturbation (1 nominal)",
    "damp_theta": "assumed: bearing and gear friction",
    "damp_L": "assumed: wall and valve losses; gives the lightly damped bellows mode zeta ~ 2 %",
    "tau_max": "paper", "P_max": "paper", "mdot_max": "paper", "g": "physics", "dt": "paper",
    "substeps": "convergence study (docs/integrator_study.md)",
    "rigid_every": "convergence study (docs/integrator_study.md)",
}

_LINKS = {1: (0.05,), 2: (0.06, 0.05), 3: (0.05, 0.04, 0.03),
          4: (0.05, 0.04, 0.035, 0.03), 5: (0.05, 0.04, 0.035, 0.03, 0.03)}


def presets(n: int, **overrides) -> ArmParams:
    """The nominal arm with ``n`` segments (presets for N = 1..5; the paper uses 1, 2, 3).

    Keyword overrides replace fields, e.g. ``presets(3, payload=0.1)``.
    """
    if not isinstance(n, int) or not (N_MIN <= n <= N_MAX):
        raise ValueError(f"n={n!r} is not supported; allowed: integers {N_MIN}..{N_MAX}")
    return ArmParams(n=n, **{"link_lengths": _LINKS[n], **overrides})
