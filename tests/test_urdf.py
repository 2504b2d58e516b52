"""The exported URDF against an independent rigid-body library (Pinocchio).

Pinocchio builds its own model from the file and computes M(q) (CRBA), G(q) and C(q, q')q'
(RNEA), the end-effector frame and its Jacobian; our torch functions must agree to float64
round-off at random configurations in the box.  This checks the dynamics and kinematics and the
URDF writer at once: a wrong frame, axis, centre of mass or inertia in either shows up here.
"""

import math

import numpy as np
import pytest
import torch

from hybridrl.plant import (bodies, coriolis, coriolis_matrix, ee_jacobian, export_urdf,
                            forward_kinematics, gravity, joint_limits, mass_matrix, presets)
from hybridrl.plant.dynamics import rigid_terms

pin = pytest.importorskip("pinocchio")

RTOL = 1e-10
CASES = {
    "n1": presets(1),
    "n2": presets(2),
    "n3": presets(3),
    "n5": presets(5),
    "n3_perturbed": presets(3, mass_scale=1.4, payload=0.25),
}


def random_configs(p, count, seed):
    """q uniform in the joint/length box, q' with a few rad/s and a few dm/s (float64)."""
    g = torch.Generator().manual_seed(seed)
    lo, hi = joint_limits(p)
    q = torch.empty(count, p.nq, dtype=torch.float64)
    th = torch.rand(count, p.n, generator=g, dtype=torch.float64)
    q[:, 0::2] = torch.tensor(lo) + th * (torch.tensor(hi) - torch.tensor(lo))
    q[:, 1::2] = p.L_min + torch.rand(count, p.n, generator=g, dtype=torch.float64) * (
        p.L_max - p.L_min)
    qd = torch.randn(count, p.nq, generator=g, dtype=torch.float64)
    qd[:, 0::2] *= 3.0
    qd[:, 1::2] *= 0.3
    return q, qd


@pytest.fixture(scope="module", params=list(CASES))
def case(request, tmp_path_factory):
    p = CASES[request.param]
    path = export_urdf(p, tmp_path_factory.mktemp("urdf") / f"{request.param}.urdf")
    model = pin.buildModelFromUrdf(str(path))
    model.gravity.linear = np.array([0.0, 0.0, -p.g])
    data = model.createData()
    q, qd = random_configs(p, 16, seed=hash(request.param) % 1000)
    ref = dict(M=[], G=[], Cqd=[], p_ee=[], J=[])
    fid = model.getFrameId("ee")
    for qi, qdi in zip(q.numpy(), qd.numpy()):
        M = pin.crba(model, data, qi)
        ref["M"].append(np.triu(M) + np.triu(M, 1).T)
        G = pin.computeGeneralizedGravity(model, data, qi).copy()
        ref["G"].append(G)
        ref["Cqd"].append(pin.rnea(model, data, qi, qdi, np.zeros(model.nv)) - G)
        pin.framesForwardKinematics(model, data, qi)
        ref["p_ee"].append(data.oMf[fid].translation.copy())
        J = pin.computeFrameJacobian(model, data, qi, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        ref["J"].append(J[:3].copy())
    ref = {k: np.stack(v) for k, v in ref.items()}
    return p, model, q, qd, ref


def assert_close(ours, ref, what, scale=None):
    """Relative agreement: |ours - ref| <= RTOL * scale entrywise, scale = max|ref| unless given
    (the bias C q' is identically zero at N = 1, so it is measured against |M| |q'|^2)."""
    ours = ours.detach().numpy() if isinstance(ours, torch.Tensor) else ours
    scale = np.abs(ref).max() if scale is None else scale
    err = np.abs(ours - ref).max()
    assert err <= RTOL * scale, f"{what}: max abs error {err:.3e} vs scale {scale:.3e}"


def test_model_structure(case):
    p, model, *_ = case
    names = list(model.names)[1:]
    assert names == [f"{s}_{i + 1}" for i in range(p.n) for s in ("theta", "L")]
    assert model.nq == model.nv == p.nq
    # joint values are q itself: one coordinate per joint, in q order
    assert list(model.idx_qs)[1:] == list(range(p.nq))
    lo, hi = joint_limits(p)
    np.testing.assert_allclose(model.lowerPositionLimit[0::2], lo)
    np.testing.assert_allclose(model.upperPositionLimit[0::2], hi)
    np.testing.assert_allclose(model.lowerPositionLimit[1::2], p.L_min)
    np.testing.assert_allclose(model.upperPositionLimit[1::2], p.L_max)
    np.testing.assert_allclose(model.effortLimit[0::2], p.tau_max)
    total = sum(b.mass for b in bodies(p))
    assert math.isclose(sum(i.mass for i in model.inertias), total, rel_tol=1e-14)
    # the ee frame sits at ee_offset in the last top-plate frame
    fid = model.getFrameId("ee")
    assert model.frames[fid].parentJoint == p.nq
    np.testing.assert_allclose(model.frames[fid].placement.translation, p.ee_offset, atol=1e-15)


def test_mass_matrix(case):
    p, _, q, _, ref = case
    assert_close(mass_matrix(p, q), ref["M"], "M(q)")
    assert_close(rigid_terms(p, q, torch.zeros_like(q))[0], ref["M"], "rigid_terms M")


def test_gravity(case):
    p, _, q, _, ref = case
    assert_close(gravity(p, q), ref["G"], "G(q)")
    assert_close(rigid_terms(p, q, torch.zeros_like(q))[1], ref["G"], "rigid_terms b at q'=0")


def test_coriolis(case):
    p, _, q, qd, ref = case
    scale = max(np.abs(ref["Cqd"]).max(), np.abs(ref["M"]).max() * qd.abs().max().item() ** 2)
    assert_close(coriolis(p, q, qd), ref["Cqd"], "C(q,q')q'", scale)
    Cqd = (coriolis_matrix(p, q, qd) @ qd.unsqueeze(-1)).squeeze(-1)
    assert_close(Cqd, ref["Cqd"], "coriolis_matrix @ q'", scale)
    assert_close(rigid_terms(p, q, qd)[1], ref["Cqd"] + ref["G"], "rigid_terms b = Cq' + G")


def test_end_effector(case):
    p, _, q, _, ref = case
    assert_close(forward_kinematics(p, q), ref["p_ee"], "p_ee")
    assert_close(ee_jacobian(p, q), ref["J"], "ee Jacobian (linear, world-aligned)")


def test_export_returns_path(tmp_path):
    path = tmp_path / "arm.urdf"
    assert export_urdf(presets(2), path) == path
    text = path.read_text()
    assert text.count("<joint ") == 5 and 'name="ee"' in text
