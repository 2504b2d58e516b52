"""Kinematics and collision geometry: Jacobian vs finite differences, the closed-form touching
angle vs a brute-force 3-D cylinder intersection, and the collision report/potential."""

import math

import pytest
import torch

from hybridrl.plant import (collision_potential, collision_report, ee_jacobian,
                            forward_kinematics, joint_limits, presets, touching_angle)
from hybridrl.plant.kinematics import _segment_distance, bellows_axes, segment_frames

F64 = torch.float64


def random_q(p, count, seed, pitch_range=None):
    """Uniform configurations; pitch angles in the joint box unless ``pitch_range`` is given."""
    g = torch.Generator().manual_seed(seed)
    lo, hi = (torch.tensor(v, dtype=F64) for v in joint_limits(p))
    if pitch_range is not None:
        for i in range(p.n):
            if p.is_pitch(i):
                lo[i], hi[i] = -pitch_range, pitch_range
    q = torch.empty(count, p.nq, dtype=F64)
    q[:, 0::2] = lo + torch.rand(count, p.n, generator=g, dtype=F64) * (hi - lo)
    q[:, 1::2] = p.L_min + torch.rand(count, p.n, generator=g, dtype=F64) * (p.L_max - p.L_min)
    return q


# ---------------------------------------------------------------------------------------------
# Jacobian
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("n", [1, 2, 3, 4, 5])
def test_ee_jacobian_matches_finite_differences(n):
    p = presets(n)
    q = random_q(p, 8, seed=n, pitch_range=math.pi)
    J = ee_jacobian(p, q)
    eps = 1e-6
    cols = []
    for j in range(p.nq):
        dq = torch.zeros(p.nq, dtype=F64)
        dq[j] = eps
        cols.append((forward_kinematics(p, q + dq) - forward_kinematics(p, q - dq)) / (2 * eps))
    J_fd = torch.stack(cols, -1)
    err = (J - J_fd).abs().max().item()
    assert err < 1e-9 * J.abs().max().item(), f"max |J - J_fd| = {err:.3e}"


# ---------------------------------------------------------------------------------------------
# Brute-force geometry: the bellows as solid cylinders of radius R in 3-D
# ---------------------------------------------------------------------------------------------
def _unit_grid(n_az=64, n_side=16, n_rad=5):
    """Surface samples of a unit cylinder as (cos, sin, radius fraction, axial fraction).

    The azimuths are multiples of 2 pi / 64, so they contain the bend plane (azimuth 0, pi),
    where the closed form says the first contact lies; the rest are the brute force."""
    az = torch.arange(n_az, dtype=F64) * (2 * math.pi / n_az)
    c, s = torch.cos(az), torch.sin(az)
    side = [(c, s, torch.ones_like(c), torch.full_like(c, a))
            for a in torch.linspace(0, 1, n_side, dtype=F64).tolist()]
    caps = [(c, s, torch.full_like(c, r), torch.full_like(c, a))
            for r in torch.linspace(0, 1, n_rad, dtype=F64).tolist() for a in (0.0, 1.0)]
    cols = [torch.cat(v) for v in zip(*(side + caps))]
    return torch.stack(cols, -1)  # [P, 4]


GRID = _unit_grid()


def cylinder_points(R_frame, bottom, top, radius):
    """World surface points of solid cylinders.  R_frame [..., 3, 3], bottom/top [..., 3] ->
    [..., P, 3]."""
    x, y = R_frame[..., :, 0], R_frame[..., :, 1]
    c, s, r, a = (GRID[:, k] for k in range(4))
    radial = radius * r.unsqueeze(-1) * (c.unsqueeze(-1) * x.unsqueeze(-2)
                                         + s.unsqueeze(-1) * y.unsqueeze(-2))
    axial = a.unsqueeze(-1) * (top - bottom).unsqueeze(-2)
    return bottom.unsqueeze(-2) + radial + axial


def inside_cylinder(points, bottom, top, radius, tol=1e-12):
    """Whether each point lies in the solid cylinder.  points [..., P, 3] -> [..., P] bool."""
    axis = top - bottom
    length = axis.norm(dim=-1, keepdim=True)
    e = (axis / length).unsqueeze(-2)
    d = points - bottom.unsqueeze(-2)
    s = (d * e).sum(-1)
    radial = (d - s.unsqueeze(-1) * e).norm(dim=-1)
    return (s >= -tol) & (s <= length + tol) & (radial <= radius + tol)


def bellows_intersect(p, q, i, j):
    """Brute force: do solid bellows i and j (0-based) intersect?  q [..., 2N] -> [...] bool.

    Two convex solids intersect iff a surface point of one lies inside the other (neither can
    contain the other whole here); the surfaces are sampled on ``GRID``."""
    R, _, _ = segment_frames(p, q)
    bot, top = bellows_axes(p, q)
    pa = cylinder_points(R[..., i, :, :], bot[..., i, :], top[..., i, :], p.R_plate)
    pb = cylinder_points(R[..., j, :, :], bot[..., j, :], top[..., j, :], p.R_plate)
    a_in_b = inside_cylinder(pa, bot[..., j, :], top[..., j, :], p.R_plate).any(-1)
    b_in_a = inside_cylinder(pb, bot[..., i, :], top[..., i, :], p.R_plate).any(-1)
    return a_in_b | b_in_a


def first_contact_angle(p, i, sign, q_base):
    """Smallest |theta_i| (rad), bent with ``sign``, at which bellows i-1 and i intersect:
    a grid over [0, pi] in steps of 0.01 rad, refined by factors of 10 down to 1e-5 rad."""
    def first_hit(angles):
        q = q_base.expand(len(angles), -1).clone()
        q[:, 2 * i] = sign * angles
        h = bellows_intersect(p, q, i - 1, i)
        assert h.any(), "the bellows never touch on this grid"
        k = int(h.nonzero()[0])
        assert k > 0, "the bellows already intersect at the grid's first angle"
        return angles[k - 1].item(), angles[k].item()

    lo, hi = first_hit(torch.arange(0, math.pi, 1e-2, dtype=F64))
    for step in (1e-3, 1e-4, 1e-5):
        lo, hi = first_hit(torch.arange(lo, hi + step / 2, step, dtype=F64))
    return hi


TOUCH_CASES = {  # name: (params, pitch joint index); R_plate = 30 mm throughout
    "n3_l40mm": (presets(3), 1),             # l > R: 2 atan(l / R)
    "n2_l50mm": (presets(2), 1),
    "n5_l30mm_joint4": (presets(5), 3),      # l = R: both branches give pi/2
    "n3_l20mm": (presets(3).replace(link_lengths=(0.05, 0.02, 0.03)), 1),  # l < R: asin(l / R)
    "n3_l10mm": (presets(3).replace(link_lengths=(0.05, 0.01, 0.03)), 1),
}


@pytest.mark.parametrize("name", list(TOUCH_CASES))
def test_touching_angle_matches_brute_force(name):
    p, i = TOUCH_CASES[name]
    t = touching_angle(p, i)
    assert p.is_pitch(i) and 0 < t < math.pi
    g = torch.Generator().manual_seed(7)
    for sign in (1.0, -1.0):
        # other joints and lengths random: the closed form does not depend on them
        q = random_q(p, 1, seed=int(torch.randint(0, 10**6, (1,), generator=g)))[0]
        found = first_contact_angle(p, i, sign, q)
        assert abs(found - t) < 2e-5, (
            f"{name}: brute-force first contact {found:.6f} rad, closed form {t:.6f} rad")


def test_yaw_joints_never_bring_bellows_together():
    p = presets(3)
    assert math.isinf(touching_angle(p, 0)) and math.isinf(touching_angle(p, 2))
    q = random_q(p, 256, seed=3)
    q[:, 2] = 0.0  # straight pitch: only the yaw joints move
    q[:, 0] = torch.linspace(-math.pi, math.pi, 256, dtype=F64)
    q[:, 4] = torch.linspace(math.pi, -math.pi, 256, dtype=F64)
    for i in range(p.n - 1):
        assert not bellows_intersect(p, q, i, i + 1).any()
    lo, hi = joint_limits(p)
    assert lo[0] == -math.pi and hi[2] == math.pi and hi[1] == touching_angle(p, 1)


# ---------------------------------------------------------------------------------------------
# collision_report and collision_potential
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["n3_l40mm", "n3_l20mm", "n5_l30mm_joint4"])
def test_collision_report_adjacent_is_exact(name):
    p, _ = TOUCH_CASES[name]
    q = random_q(p, 600, seed=11, pitch_range=math.pi)
    adj, _ = collision_report(p, q)
    brute = torch.zeros_like(adj)
    near = torch.zeros_like(adj)  # within the sampling resolution of a touching angle
    for i in range(1, p.n):
        t = touching_angle(p, i)
        if math.isinf(t):
            assert not bellows_intersect(p, q, i - 1, i).any()
            continue
        brute |= bellows_intersect(p, q, i - 1, i)
        near |= (q[:, 2 * i].abs() - t).abs() < 1e-4
    keep = ~near
    assert 50 < int(brute[keep].sum()) < int(keep.sum()) - 50, "sample misses one of the classes"
    bad = (adj != brute) & keep
    assert not bad.any(), f"{int(bad.sum())} configs flagged differently, e.g. q = {q[bad][0]}"


def test_collision_report_non_adjacent():
    """Non-adjacent pairs: flagged exactly when the bellows' capsules (radius R about the axes)
    overlap; every brute-force cylinder intersection is flagged (the capsule is conservative)."""
    p = presets(5)
    q = random_q(p, 800, seed=5, pitch_range=math.pi)
    _, non = collision_report(p, q)
    bot, top = bellows_axes(p, q)
    s = torch.linspace(0, 1, 161, dtype=F64).view(-1, 1)
    d_min = torch.full(q.shape[:1], math.inf, dtype=F64)
    cyl = torch.zeros_like(non)
    for i in range(p.n):
        for j in range(i + 2, p.n):
            a = bot[:, None, i] + s * (top[:, None, i] - bot[:, None, i])  # [B, S, 3]
            b = bot[:, None, j] + s * (top[:, None, j] - bot[:, None, j])
            d_brute = torch.cdist(a, b).amin((-1, -2))
            d_exact = _segment_distance(bot[:, i], top[:, i], bot[:, j], top[:, j])
            assert (d_exact <= d_brute + 1e-12).all()
            assert (d_brute - d_exact).max() < 6e-4  # sampling step x segment length
            d_min = torch.minimum(d_min, d_brute)
            cyl |= bellows_intersect(p, q, i, j)
    keep = (d_min - 2 * p.R_plate).abs() > 6e-4
    assert 20 < int(non[keep].sum()) < int(keep.sum()) - 20, "sample misses one of the classes"
    assert (non[keep] == (d_min[keep] < 2 * p.R_plate)).all()
    assert cyl.any() and non[cyl].all(), "a cylinder intersection was not flagged"


def test_collision_potential_zero_away_positive_near():
    p = presets(3)
    t = touching_angle(p, 1)
    margin = 0.15
    q = random_q(p, 2000, seed=9, pitch_range=t)
    phi = collision_potential(p, q, margin=margin)
    assert (phi >= 0).all()
    pitch = q[:, 2].abs()
    far = pitch < t - margin
    # within the joint box no non-adjacent pair comes near at N = 3, so only the pitch counts
    assert far.sum() > 100 and (phi[far] == 0).all()
    near = pitch > t - margin + 1e-6
    assert near.sum() > 20 and (phi[near] > 0).all()
    # the adjacent term reaches 1 at contact and grows monotonically toward it
    q1 = q[:1].expand(50, -1).clone()
    q1[:, 2] = torch.linspace(t - margin, t, 50, dtype=F64)
    ph = collision_potential(p, q1, margin=margin)
    assert ph[0] == 0 and abs(ph[-1].item() - 1.0) < 1e-12 and (ph.diff() > 0).all()


def test_collision_potential_non_adjacent_term():
    """Phi less its documented adjacent terms is the non-adjacent term: zero while every capsule
    pair is farther apart than 2R + margin R, positive once one comes closer.  Within the joint
    box no such pair comes close (see the report), so the sample bends beyond it."""
    p = presets(5)
    q = random_q(p, 3000, seed=13, pitch_range=math.pi)
    margin = 0.15
    phi = collision_potential(p, q, margin=margin)
    for i in range(p.n):
        t = touching_angle(p, i)
        if not math.isinf(t):
            phi = phi - ((q[:, 2 * i].abs() - (t - margin)).clamp_min(0) / margin) ** 2
    bot, top = bellows_axes(p, q)
    d = torch.stack([_segment_distance(bot[:, i], top[:, i], bot[:, j], top[:, j])
                     for i in range(p.n) for j in range(i + 2, p.n)], -1).amin(-1)
    dm = margin * p.R_plate
    close, clear = d < 2 * p.R_plate + dm - 1e-9, d > 2 * p.R_plate + dm
    assert close.sum() > 20 and (phi[close] > 1e-12).all()
    assert clear.sum() > 100 and (phi[clear].abs() < 1e-9).all()
