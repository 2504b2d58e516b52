"""Kinematics of the chain: segment frames, rigid bodies, forward kinematics, Jacobians and
collision geometry.  Batched over leading dimensions; follows the dtype/device of ``q``.

Frames (world: base at the origin, z up, gravity along -z):

* ``R_i`` rotation of segment ``i`` after its revolute joint: R_i = R_{i-1} Rot(axis_i, theta_i)
  with axis_i = z (yaw, paper joints 1, 3, 5) or y (pitch, paper joints 2, 4);
* ``o_rev_i`` the revolute joint's origin = top-plate centre of segment ``i-1`` (base for i=0);
* ``o_plate_i = o_rev_i + R_i [0, 0, l_i + L_i]``, the top plate of bellows ``i``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import torch

from .params import ArmParams


# ---------------------------------------------------------------------------------------------
# Rigid bodies of the chain (the same bodies are written to URDF by ``urdf.py``)
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Body:
    """A rigid body fixed in one segment frame.

    frame: index into the list of joints (0..2N-1); the body moves with joint ``frame`` and all
    joints before it.  Even indices (revolute joints) use the frame (o_rev_i, R_i); odd indices
    (prismatic joints) use (o_plate_i, R_i).
    """

    name: str
    frame: int
    mass: float  # kg
    com: tuple  # m, in the body frame
    inertia: tuple  # kg m^2, 3x3 row-major about the COM, body frame axes


def _combine(parts):
    """Combine (mass, com, inertia3x3) point/solid parts into one body (parallel-axis theorem)."""
    m = sum(pm for pm, _, _ in parts)
    if m <= 0:
        return 0.0, (0.0, 0.0, 0.0), (0.0,) * 9
    c = [sum(pm * pc[k] for pm, pc, _ in parts) / m for k in range(3)]
    inertia = [[0.0] * 3 for _ in range(3)]
    for pm, pc, pI in parts:
        d = [pc[k] - c[k] for k in range(3)]
        d2 = sum(x * x for x in d)
        for a in range(3):
            for b in range(3):
                inertia[a][b] += pI[a][b] + pm * ((d2 if a == b else 0.0) - d[a] * d[b])
    return m, tuple(c), tuple(inertia[a][b] for a in range(3) for b in range(3))


def _diag(x, y, z):
    return [[x, 0.0, 0.0], [0.0, y, 0.0], [0.0, 0.0, z]]


@lru_cache(maxsize=64)
def bodies(p: ArmParams) -> tuple:
    """The rigid bodies of the chain, two per segment, as ``Body`` records.

    * ``housing_i`` (moves with theta_i): motor + bracket as a solid cylinder of radius r_motor
      over the link length, the bellows' bottom plate (disc, radius R) and half the folded wall
      (thin ring, radius R) at the link's end;
    * ``plate_i`` (moves with L_i): the top plate and the other half of the wall; the last one
      also carries the end effector (solid sphere) and the payload (point mass) at ``ee_offset``.
    Every mass and inertia is multiplied by ``mass_scale``.
    """
    s = p.mass_scale
    R = p.R_plate
    out = []
    for i in range(p.n):
        li, mm = p.link_lengths[i], p.m_motor[i]
        rm = p.r_motor
        parts = [
            (mm, (0.0, 0.0, li / 2), _diag(mm * (3 * rm**2 + li**2) / 12,
                                           mm * (3 * rm**2 + li**2) / 12, mm * rm**2 / 2)),
            (p.m_plate, (0.0, 0.0, li), _diag(p.m_plate * R**2 / 4, p.m_plate * R**2 / 4,
                                              p.m_plate * R**2 / 2)),
            (p.m_wall / 2, (0.0, 0.0, li), _diag(p.m_wall / 4 * R**2, p.m_wall / 4 * R**2,
                                                 p.m_wall / 2 * R**2)),
        ]
        m, c, inertia = _combine(parts)
        out.append(Body(f"housing_{i + 1}", 2 * i, m * s, c, tuple(v * s for v in inertia)))
        parts = [
            (p.m_plate, (0.0, 0.0, 0.0), _diag(p.m_plate * R**2 / 4, p.m_plate * R**2 / 4,
                                               p.m_plate * R**2 / 2)),
            (p.m_wall / 2, (0.0, 0.0, 0.0), _diag(p.m_wall / 4 * R**2, p.m_wall / 4 * R**2,
                                                  p.m_wall / 2 * R**2)),
        ]
        if i == p.n - 1:
            I_ee = 2 / 5 * p.m_ee * p.r_ee**2
            parts.append((p.m_ee, p.ee_offset, _diag(I_ee, I_ee, I_ee)))
            if p.payload > 0:
                parts.append((p.payload, p.ee_offset, _diag(0.0, 0.0, 0.0)))
        m, c, inertia = _combine(parts)
        out.append(Body(f"plate_{i + 1}", 2 * i + 1, m * s, c, tuple(v * s for v in inertia)))
    return tuple(out)


@lru_cache(maxsize=64)
def _body_tensors(p: ArmParams, dtype: torch.dtype, device: str):
    bs = bodies(p)
    mass = torch.tensor([b.mass for b in bs], dtype=dtype, device=device)
    com = torch.tensor([b.com for b in bs], dtype=dtype, device=device)
    inertia = torch.tensor([b.inertia for b in bs], dtype=dtype, device=device).reshape(-1, 3, 3)
    nj = p.nq
    # anc[b, j] = 1 if joint j moves body b (j <= b.frame)
    anc = torch.tensor([[1.0 if j <= b.frame else 0.0 for j in range(nj)] for b in bs],
                       dtype=dtype, device=device)
    rev = torch.tensor([1.0 if j % 2 == 0 else 0.0 for j in range(nj)], dtype=dtype,
                       device=device)
    # strictly-before mask for joint origins: before[k, j] = 1 if j < k
    before = torch.tensor([[1.0 if j < k else 0.0 for j in range(nj)] for k in range(nj)],
                          dtype=dtype, device=device)
    return mass, com, inertia, anc, rev, before


# ---------------------------------------------------------------------------------------------
# Frames
# ---------------------------------------------------------------------------------------------
def mm3(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Small batched matrix product by broadcasting (much faster than bmm for 3x3 on the CPU)."""
    return (a.unsqueeze(-1) * b.unsqueeze(-3)).sum(-2)


def mv3(a: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Small batched matrix-vector product a @ v by broadcasting."""
    return (a * v.unsqueeze(-2)).sum(-1)


def _rot(axis: str, c: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    o, z = torch.ones_like(c), torch.zeros_like(c)
    if axis == "z":
        rows = [c, -s, z, s, c, z, z, z, o]
    else:  # y
        rows = [c, z, s, z, o, z, -s, z, c]
    return torch.stack(rows, dim=-1).reshape(*c.shape, 3, 3)


def segment_frames(p: ArmParams, q: torch.Tensor):
    """Segment rotations and origins.

    q: [..., 2N] -> (R [..., N, 3, 3], o_rev [..., N, 3], o_plate [..., N, 3]).
    """
    _check_q(p, q)
    theta, L = q[..., 0::2], q[..., 1::2]
    c, s = torch.cos(theta), torch.sin(theta)
    Rs, o_rev, o_plate = [], [], []
    R_prev = None
    o_prev = torch.zeros(*q.shape[:-1], 3, dtype=q.dtype, device=q.device)
    for i in range(p.n):
        Ri = _rot("y" if p.is_pitch(i) else "z", c[..., i], s[..., i])
        if R_prev is not None:
            Ri = mm3(R_prev, Ri)
        o_rev.append(o_prev)
        o_prev = o_prev + Ri[..., :, 2] * (p.link_lengths[i] + L[..., i]).unsqueeze(-1)
        o_plate.append(o_prev)
        Rs.append(Ri)
        R_prev = Ri
    return torch.stack(Rs, -3), torch.stack(o_rev, -2), torch.stack(o_plate, -2)


def _check_q(p: ArmParams, q: torch.Tensor):
    if q.shape[-1] != p.nq:
        raise ValueError(f"q has last dimension {q.shape[-1]}, expected 2N = {p.nq}")


def joint_axes(p: ArmParams, R: torch.Tensor) -> torch.Tensor:
    """World joint axes in q order.  R: [..., N, 3, 3] -> [..., 2N, 3]."""
    axes = []
    for i in range(p.n):
        axes.append(R[..., i, :, 1] if p.is_pitch(i) else R[..., i, :, 2])
        axes.append(R[..., i, :, 2])
    return torch.stack(axes, -2)


def forward_kinematics(p: ArmParams, q: torch.Tensor) -> torch.Tensor:
    """End-effector position (m).  q: [..., 2N] -> p_ee: [..., 3]."""
    R, _, o_plate = segment_frames(p, q)
    off = torch.tensor(p.ee_offset, dtype=q.dtype, device=q.device)
    return o_plate[..., -1, :] + mv3(R[..., -1, :, :], off)


def max_reach(p: ArmParams) -> float:
    """Upper bound of |p_ee| over the box (m): every length at L_max, the chain straight."""
    ex, ey, ez = p.ee_offset
    axial = sum(p.link_lengths) + p.n * p.L_max + ez
    return math.hypot(axial, math.hypot(ex, ey))


def body_poses(p: ArmParams, q: torch.Tensor):
    """World COMs [..., nb, 3] and rotations [..., nb, 3, 3] of ``bodies(p)``, plus frames."""
    R, o_rev, o_plate = segment_frames(p, q)
    _, com, _, _, _, _ = _body_tensors(p, q.dtype, str(q.device))
    # body frames: even index -> (o_rev_i, R_i), odd -> (o_plate_i, R_i)
    Rb = R.repeat_interleave(2, dim=-3)  # [..., 2N, 3, 3]
    ob = torch.stack([o_rev, o_plate], dim=-2).flatten(-3, -2)  # [..., 2N, 3]
    c = ob + mv3(Rb, com)
    return c, Rb, R, o_rev, o_plate


def joint_origins(p: ArmParams, R, o_rev) -> torch.Tensor:
    """Points on each joint axis in q order: [..., 2N, 3] (the prismatic ones at L = 0)."""
    pts = []
    for i in range(p.n):
        pts.append(o_rev[..., i, :])
        pts.append(o_rev[..., i, :] + R[..., i, :, 2] * p.link_lengths[i])
    return torch.stack(pts, -2)


def point_jacobian(rev, anc_mask, axes, origins, points):
    """Linear Jacobians of points.  axes/origins: [..., nj, 3]; points: [..., np, 3];
    anc_mask: [np, nj] -> J: [..., np, nj, 3] (column j is d point / d q_j)."""
    a = axes.unsqueeze(-3)
    r = points.unsqueeze(-2) - origins.unsqueeze(-3)
    Jr = torch.linalg.cross(a.expand_as(r), r, dim=-1)
    J = torch.where(rev.view(-1, 1) > 0, Jr, a.expand_as(r))
    return J * anc_mask.unsqueeze(-1)


def ee_jacobian(p: ArmParams, q: torch.Tensor) -> torch.Tensor:
    """d p_ee / d q.  q: [..., 2N] -> [..., 3, 2N]."""
    R, o_rev, o_plate = segment_frames(p, q)
    axes = joint_axes(p, R)
    orig = joint_origins(p, R, o_rev)
    off = torch.tensor(p.ee_offset, dtype=q.dtype, device=q.device)
    pe = (o_plate[..., -1, :] + mv3(R[..., -1, :, :], off)).unsqueeze(-2)
    rev = _body_tensors(p, q.dtype, str(q.device))[4]
    anc = torch.ones(1, p.nq, dtype=q.dtype, device=q.device)
    return point_jacobian(rev, anc, axes, orig, pe)[..., 0, :, :].transpose(-1, -2)


# ---------------------------------------------------------------------------------------------
# Collision geometry
# ---------------------------------------------------------------------------------------------
def touching_angle(p: ArmParams, i: int) -> float:
    """Exact bend angle (rad) at which bellows ``i-1`` and ``i`` touch across pitch joint ``i``.

    In the bend plane both bellows are strips of half-width R; the lower one ends at the pivot,
    the upper one starts a housing length l = link_lengths[i] beyond it.  The first contact is
    the upper bellows' inner base corner reaching the lower bellows' top rim corner, at
    2 atan(l / R) for l >= R, or the lower rim corner entering the upper strip at asin(l / R)
    for l < R.  Yaw joints turn a segment about its own axis and never bring bellows together.
    """
    if not p.is_pitch(i):
        return math.inf
    l, R = p.link_lengths[i], p.R_plate
    return 2 * math.atan(l / R) if l >= R else math.asin(l / R)


def joint_limits(p: ArmParams, margin: float = 0.0):
    """Joint-angle box (rad) per joint: yaw in [-pi, pi]; pitch within touching angle - margin.

    Returns (lo, hi) as tuples of length N.
    """
    lo, hi = [], []
    for i in range(p.n):
        t = touching_angle(p, i)
        lim = math.pi if math.isinf(t) else min(math.pi, t - margin)
        lo.append(-lim)
        hi.append(lim)
    return tuple(lo), tuple(hi)


def _segment_distance(p1, q1, p2, q2):
    """Distance between line segments [p1, q1] and [p2, q2]; batched [..., 3] -> [...]."""
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a = (d1 * d1).sum(-1)
    e = (d2 * d2).sum(-1)
    f = (d2 * r).sum(-1)
    c = (d1 * r).sum(-1)
    b = (d1 * d2).sum(-1)
    den = (a * e - b * b).clamp_min(1e-18)
    s = ((b * f - c * e) / den).clamp(0, 1)
    t = ((b * s + f) / e.clamp_min(1e-18)).clamp(0, 1)
    s = ((b * t - c) / a.clamp_min(1e-18)).clamp(0, 1)
    return ((p1 + d1 * s.unsqueeze(-1)) - (p2 + d2 * t.unsqueeze(-1))).norm(dim=-1)


def bellows_axes(p: ArmParams, q: torch.Tensor):
    """Bellows axis segments: (bottom [..., N, 3], top [..., N, 3]) in world coordinates."""
    R, o_rev, o_plate = segment_frames(p, q)
    ll = torch.tensor(p.link_lengths, dtype=q.dtype, device=q.device)
    bottom = o_rev + R[..., :, :, 2] * ll.unsqueeze(-1)
    return bottom, o_plate


def collision_report(p: ArmParams, q: torch.Tensor):
    """Collision flags.  q: [..., 2N] -> (adjacent [...] bool, non_adjacent [...] bool).

    Adjacent pairs use the exact touching angle; non-adjacent pairs (i, j >= i + 2) are capsules
    of radius R around the bellows axes (conservative: a capsule contains the cylinder).
    """
    theta = q[..., 0::2]
    adj = torch.zeros(q.shape[:-1], dtype=torch.bool, device=q.device)
    for i in range(1, p.n):
        t = touching_angle(p, i)
        if not math.isinf(t):
            adj = adj | (theta[..., i].abs() >= t)
    non = torch.zeros_like(adj)
    if p.n >= 3:
        bot, top = bellows_axes(p, q)
        for i in range(p.n):
            for j in range(i + 2, p.n):
                d = _segment_distance(bot[..., i, :], top[..., i, :], bot[..., j, :], top[..., j, :])
                non = non | (d < 2 * p.R_plate)
    return adj, non


def collision_potential(p: ArmParams, q: torch.Tensor, margin: float = 0.15) -> torch.Tensor:
    """Smooth collision potential Phi(q) >= 0 (zero away from every collision).

    Adjacent pairs: ((|theta_i| - (theta_touch_i - margin))_+ / margin)^2 per pitch joint, which
    reaches 1 at contact.  Non-adjacent pairs: ((2R + d_m - d)_+ / d_m)^2 with d_m = margin * R
    (the same relative margin on the capsule distance).  q: [..., 2N] -> [...].
    """
    theta = q[..., 0::2]
    phi = torch.zeros(q.shape[:-1], dtype=q.dtype, device=q.device)
    for i in range(1, p.n):
        t = touching_angle(p, i)
        if not math.isinf(t):
            phi = phi + ((theta[..., i].abs() - (t - margin)).clamp_min(0) / margin) ** 2
    if p.n >= 3:
        bot, top = bellows_axes(p, q)
        dm = margin * p.R_plate
        for i in range(p.n):
            for j in range(i + 2, p.n):
                d = _segment_distance(bot[..., i, :], top[..., i, :], bot[..., j, :], top[..., j, :])
                phi = phi + ((2 * p.R_plate + dm - d).clamp_min(0) / dm) ** 2
    return phi
