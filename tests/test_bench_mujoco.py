"""The MuJoCo reference of ``scripts/bench_env.py`` is the same chain as the plant's rigid part.

MuJoCo builds its own model from ``mujoco_mjcf(p)``; its joint-space inertia matrix and its
bias force at q' = 0 (the gravity vector) must equal ``mass_matrix`` and ``gravity`` at random
configurations in the box, to round-off.  The options (1 ms Euler, no contacts, motors in q order)
and one rollout step under gravity-holding inputs are checked too.  Skipped without MuJoCo (the
optional ``bench`` extra), except the check that the script says so.
"""

import sys

import numpy as np
import pytest
import torch

from hybridrl.plant import bodies, gravity, joint_limits, mass_matrix, presets
from scriptload import load_script

bench = load_script("scripts/bench_env.py", "bench_env_under_test")

RTOL = 1e-10
CASES = {"n1": presets(1), "n3": presets(3), "n5": presets(5),
         "n3_perturbed": presets(3, mass_scale=1.4, payload=0.25)}


def test_missing_mujoco_is_a_note(monkeypatch):
    monkeypatch.setitem(sys.modules, "mujoco", None)  # import mujoco raises ImportError
    assert bench.load_mujoco() == (None, "not installed")


def _mujoco():
    mujoco, why_not = bench.load_mujoco()
    if mujoco is None:
        pytest.skip(f"mujoco: {why_not}")
    return mujoco


def random_configs(p, count, seed):
    """q [count, 2N] uniform in the box of ``joint_limits`` and [L_min, L_max] (float64)."""
    lo_th, hi_th = joint_limits(p)
    lo = torch.tensor([v for i in range(p.n) for v in (lo_th[i], p.L_min)], dtype=torch.float64)
    hi = torch.tensor([v for i in range(p.n) for v in (hi_th[i], p.L_max)], dtype=torch.float64)
    g = torch.Generator().manual_seed(seed)
    return lo + torch.rand(count, p.nq, generator=g, dtype=torch.float64) * (hi - lo)


def full_inertia(mujoco, m, d):
    """Dense M(q) by M e_j, column by column (``mj_mulM`` keeps its signature across 3.x/4.x)."""
    M = np.zeros((m.nv, m.nv))
    e, col = np.zeros(m.nv), np.zeros(m.nv)
    for j in range(m.nv):
        e[:] = 0.0
        e[j] = 1.0
        mujoco.mj_mulM(m, d, col, e)
        M[:, j] = col
    return M


@pytest.mark.parametrize("name", list(CASES))
def test_same_chain(name):
    mujoco = _mujoco()
    p = CASES[name]
    m = mujoco.MjModel.from_xml_string(bench.mujoco_mjcf(p))
    d = mujoco.MjData(m)
    assert m.nq == m.nv == m.nu == p.nq
    names = [m.joint(j).name for j in range(m.njnt)]
    assert names == [f"{s}_{i + 1}" for i in range(p.n) for s in ("theta", "L")]
    hinge, slide = mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE
    assert list(m.jnt_type) == [hinge, slide] * p.n
    assert list(m.actuator_trnid[:, 0]) == list(range(p.nq))  # ctrl in q order
    assert np.isclose(m.body_mass.sum(), sum(b.mass for b in bodies(p)), rtol=1e-14)
    q = random_configs(p, 8, seed=len(name))
    M_ref, G_ref = mass_matrix(p, q).numpy(), gravity(p, q).numpy()
    for qb, Mb, Gb in zip(q.numpy(), M_ref, G_ref):
        d.qpos[:], d.qvel[:] = qb, 0.0
        mujoco.mj_forward(m, d)
        M = full_inertia(mujoco, m, d)
        assert np.abs(M - Mb).max() <= RTOL * np.abs(Mb).max(), (M, Mb)
        # qfrc_bias = C(q, q') q' + G(q), so G at q' = 0
        assert np.abs(d.qfrc_bias - Gb).max() <= RTOL * np.abs(Gb).max(), (d.qfrc_bias, Gb)


def test_options():
    mujoco = _mujoco()
    m = mujoco.MjModel.from_xml_string(bench.mujoco_mjcf(presets(3)))
    assert m.opt.timestep == bench.MUJOCO_DT == 1e-3
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    assert m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT
    assert np.allclose(m.opt.gravity, [0.0, 0.0, -presets(3).g])
    assert not m.jnt_limited.any() and not m.dof_damping.any() and not m.dof_armature.any()


@pytest.mark.parametrize("threads", [1, 2])
def test_rollout_env_step(threads):
    """One env step (5 x 1 ms) of the bench's rollout from rest with the gravity-holding
    inputs (``mujoco_inputs`` with zero torque noise) stays where it started."""
    mujoco = _mujoco()
    p = presets(3)
    q = random_configs(p, 6, seed=7)
    x = torch.zeros(6, p.nx, dtype=torch.float64)
    x[:, 0::6], x[:, 2::6] = q[:, 0::2], q[:, 1::2]
    u = torch.zeros(6, p.nq, dtype=torch.float64)
    u[:, 0::2] = gravity(p, q)[:, 0::2]
    fn, k, m, state = bench._mujoco_fn(mujoco, p, x, u, threads)
    assert k == 5
    fn()
    d = mujoco.MjData(m)
    for b in range(6):
        mujoco.mj_setState(m, d, state[b], mujoco.mjtState.mjSTATE_FULLPHYSICS)
        assert d.time == pytest.approx(5e-3)
        np.testing.assert_allclose(d.qpos, q[b].numpy(), rtol=0, atol=1e-12)
        np.testing.assert_allclose(d.qvel, 0.0, rtol=0, atol=1e-10)
