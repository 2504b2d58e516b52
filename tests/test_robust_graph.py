"""The compact robust policy (issue 31): the closed-form rigid terms against the reference
implementation, the endpoint observer's residual against eq. (5) written with the library's
functions, the safety layer, the committed files' graphs (size, closed loop against the Python
composition) and the refusals."""

import math
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from hybridrl.envs import HybridArmEnv
from hybridrl.plant import kresling, presets
from hybridrl.plant.dynamics import damping_vector, rigid_terms
from hybridrl.plant.kinematics import touching_angle
from hybridrl.policy import StudentActor
from hybridrl.robust import FastRobustPolicy, student_from_robust_onnx
from hybridrl.robust_graph import (CompactRobustPolicy, carry_dim, carry_layout, closed_form,
                                   closed_form_terms)

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[1]
MODELS = ROOT / "models"
ROBUST = ["n2_robust_student", "n3_widened_robust_student"]


def _student(n=2, seed=0):
    torch.manual_seed(seed)
    a = StudentActor(4 * n + 6, n, widths=[32, 32])
    a.set_normalization(torch.randn(256, 4 * n + 6) * 0.3)
    return a.eval()


def _states(p, S, rng):
    q = np.zeros((S, p.nq))
    q[:, 0::2] = rng.uniform(-math.pi, math.pi, (S, p.n))
    q[:, 1::2] = rng.uniform(p.L_min, p.L_max, (S, p.n))
    return q, rng.normal(0.0, 1.5, (S, p.nq))


@pytest.mark.parametrize("n", [1, 2, 3])
def test_closed_form_is_the_reference_rigid_terms(n):
    """M(q) and C(q, q') q' + G(q) as polynomials equal ``rigid_terms`` (recursive Newton-Euler
    and composite rigid body, itself tested against Pinocchio) on fresh random states."""
    p = presets(n)
    cf = closed_form(p)
    q, qd = _states(p, 400, np.random.default_rng(7 + n))
    M_ref, b_ref = rigid_terms(p, torch.from_numpy(q), torch.from_numpy(qd))
    M, b = closed_form_terms(cf, q, qd)
    assert np.abs(M - M_ref.numpy()).max() <= 1e-11 * np.abs(M_ref.numpy()).max()
    assert np.abs(b - b_ref.numpy()).max() <= 1e-11 * np.abs(b_ref.numpy()).max()
    assert 0 not in cf["angles"]  # the base yaw, about gravity, never enters
    if n >= 2:
        assert 1 in cf["angles"]  # the pitch does


def _reference_update(p, cp, obs, carry):
    """The endpoint observer's new estimate (normalized) from eq. (5) over the step, written
    with the library's functions in float64: rigid_terms at both ends, the crease force without
    its Bouc-Wen part, the damping, the saturated torque."""
    n, D_s = p.n, cp.student_obs_dim
    lay = carry_layout(n)
    lim = cp.lim.double()
    x1 = obs[:, D_s:].unflatten(-1, (n, 5))
    x0 = carry[:, lay["x_prev"][0]:lay["x_prev"][1]].unflatten(-1, (n, 5))
    d = carry[:, :2 * n] * lim
    tau = carry[:, lay["a_tau_prev"][0]:lay["a_tau_prev"][1]] * p.tau_max
    tau_aug = tau + d[:, 0::2]
    tau_c = tau_aug.clamp(-p.tau_max, p.tau_max)
    Bd = damping_vector(p, torch.float64, "cpu")

    def q_qd(x):
        return (torch.stack([x[..., 0], x[..., 2]], -1).flatten(-2),
                torch.stack([x[..., 1], x[..., 3]], -1).flatten(-2))

    f = []
    for x in (x0, x1):
        q, qd = q_qd(x)
        M, b = rigid_terms(p, q, qd)
        F = kresling.crease_force(p, q[:, 1::2], torch.zeros_like(q[:, 1::2]))
        gen = torch.stack([tau_c, p.area * x[..., 4] + d[:, 1::2] - F], -1).flatten(-2)
        f.append(gen - b - Bd * qd)
    q1, qd1 = q_qd(x1)
    _, qd0 = q_qd(x0)
    M1, _ = rigid_terms(p, q1, qd1)
    r = (M1 @ (qd1 - qd0).unsqueeze(-1)).squeeze(-1) / p.dt - 0.5 * (f[0] + f[1])
    r = r + torch.stack([tau_aug - tau_c, torch.zeros_like(tau_c)], -1).flatten(-2)
    g = torch.tensor([p.dt / cp.settings["T_o"], p.dt / cp.settings["T_o_bellows"]] * n,
                     dtype=torch.float64)
    return (carry[:, :2 * n] + g * r / lim).clamp(-1.0, 1.0)


@pytest.mark.parametrize("n", [2, 3])
def test_endpoint_observer_is_eq5_over_the_step(n):
    """The compact graph's estimate update (float64) against eq. (5) integrated over the step
    between the measured ends, written independently with the library's functions."""
    p = presets(n)
    actor = _student(n)
    cp = CompactRobustPolicy(actor, p, actor.obs_dim, safety=False, dtype=torch.float64).eval()
    rng = np.random.default_rng(3)
    B = 64
    q0, qd0 = _states(p, B, rng)
    q1 = q0 + rng.normal(0, 0.01, q0.shape)
    q1[:, 1::2] = q1[:, 1::2].clip(p.L_min, p.L_max)
    qd1 = qd0 + rng.normal(0, 0.05, qd0.shape)
    P0, P1 = rng.uniform(0, p.P_max, (2, B, n))

    def meas(q, qd, P):
        return np.stack([q[:, 0::2], qd[:, 0::2], q[:, 1::2], qd[:, 1::2], P], -1).reshape(B, -1)

    obs = torch.zeros(B, cp.obs_dim, dtype=torch.float64)
    obs[:, cp.student_obs_dim:] = torch.from_numpy(meas(q1, qd1, P1))
    carry = torch.zeros(B, cp.carry_dim, dtype=torch.float64)
    lay = carry_layout(n)
    carry[:, :2 * n] = torch.from_numpy(rng.uniform(-0.2, 0.2, (B, 2 * n)))
    carry[:, lay["x_prev"][0]:lay["x_prev"][1]] = torch.from_numpy(meas(q0, qd0, P0))
    carry[:, lay["a_tau_prev"][0]:lay["a_tau_prev"][1]] = torch.from_numpy(
        rng.uniform(-1, 1, (B, n)))
    carry[:, lay["valid"][0]] = 1.0
    with torch.no_grad():
        _, c_next = cp(obs, carry)
    ref = _reference_update(p, cp, obs, carry)
    # (rows whose residual is beyond the jump guard keep their estimate)
    moved = (c_next[:, :2 * n] != carry[:, :2 * n]).any(1)
    assert moved.sum() > B // 2
    assert torch.allclose(c_next[moved, :2 * n], ref[moved], rtol=0, atol=1e-9)
    # the first call (valid = 0) only stores the state
    carry[:, lay["valid"][0]] = 0.0
    with torch.no_grad():
        _, c0 = cp(obs, carry)
    assert torch.equal(c0[:, :2 * n], carry[:, :2 * n])
    assert torch.equal(c0[:, lay["x_prev"][0]:lay["x_prev"][1]], obs[:, cp.student_obs_dim:])
    assert torch.all(c0[:, lay["valid"][0]] == 1.0)


def test_endpoint_observer_reads_a_static_load_as_tau_ext():
    """An arm held at rest by a plant carrying 0.25 kg (tau_gen = G_true + F): the estimate
    converges to tau_ext = -(G_true - G_nominal) on every channel, the sign the correction
    tau - d_hat needs."""
    from hybridrl.plant.dynamics import gravity

    p = presets(2)
    actor = _student()
    cp = CompactRobustPolicy(actor, p, actor.obs_dim, T_i=0.0, safety=False,
                             dtype=torch.float64).eval()
    q = torch.tensor([[0.3, 0.066, 0.8, 0.062]], dtype=torch.float64)
    G_true, G_nom = gravity(p.replace(payload=0.25), q), gravity(p, q)
    F = kresling.crease_force(p, q[:, 1::2], torch.zeros(1, 2, dtype=torch.float64))
    tau = G_true[:, 0::2]
    P = (G_true[:, 1::2] + F) / p.area
    meas = torch.stack([q[:, 0::2], torch.zeros(1, 2), q[:, 1::2], torch.zeros(1, 2), P],
                       -1).flatten(-2).double()
    obs = torch.zeros(1, cp.obs_dim, dtype=torch.float64)
    obs[:, cp.student_obs_dim:] = meas
    carry = torch.zeros(1, cp.carry_dim, dtype=torch.float64)
    lay = carry_layout(2)
    for _ in range(400):
        with torch.no_grad():
            _, carry = cp(obs, carry)
        carry[:, lay["a_tau_prev"][0]:lay["a_tau_prev"][1]] = tau / p.tau_max  # as applied
    d = carry[:, :4] * cp.lim.double()
    assert torch.allclose(d, -(G_true - G_nom), rtol=1e-4, atol=1e-6), (d, G_true - G_nom)
    assert float((G_true - G_nom).abs().max()) > 0.2


def test_safety_layer_caps_the_torque_toward_the_bound_only():
    p = presets(2)
    actor = _student()
    on = CompactRobustPolicy(actor, p, actor.obs_dim, safety=True).eval()
    off = CompactRobustPolicy(actor, p, actor.obs_dim, safety=False).eval()
    th_L = touching_angle(p, 1) - on.settings["safety_margin"]
    obs = torch.zeros(4, on.obs_dim)
    xm = on.student_obs_dim
    obs[:, xm + 2::5] = 0.065
    obs[:, xm + 5] = torch.tensor([0.0, th_L - 0.05, th_L - 0.05, -(th_L - 0.01)])  # pitch
    obs[:, xm + 6] = torch.tensor([0.0, 0.0, 3.0, -1.0])  # its velocity
    carry = torch.zeros(4, on.carry_dim)
    with torch.no_grad():
        a_on, _ = on(obs, carry)
        a_off, _ = off(obs, carry)
    keep = [0, 1, 3]  # channels other than the pitch torque always pass
    assert torch.equal(a_on[:, keep], a_off[:, keep])
    assert torch.equal(a_on[:2], a_off[:2])  # at rest, or slow and away from the bound: as is
    assert a_on[2, 2] == -1.0  # 3 rad/s toward the bound 0.05 rad away: full brake
    # 1 rad/s toward the lower bound 0.01 rad away: h = 0.01 - v dt - v^2 / (2 a_b) < 0 and
    # the torque is held at or above -k_h h (up, away from the bound)
    st = on.settings
    h = 0.01 - 1.0 * p.dt - 1.0 / (2 * st["brake_accel"])
    assert h < 0
    assert float(a_on[3, 2]) == pytest.approx(max(float(a_off[3, 2]), -st["safety_gain"] * h),
                                              abs=1e-5)


@pytest.mark.parametrize("name", ROBUST)
def test_committed_graph_is_compact(name):
    m = onnx.load(str(MODELS / f"{name}.onnx"))
    assert len(m.graph.node) <= 60, len(m.graph.node)
    meta = student_from_robust_onnx(MODELS / f"{name}.onnx")[1]
    assert meta["robust"]["observer"] == "endpoint" and meta["robust"]["safety"] is True
    assert meta["carry_dim"] == carry_dim(int(meta["N"]))


@pytest.mark.parametrize("name", ROBUST)
def test_committed_onnx_alone_in_closed_loop_matches_the_python_composition(name):
    """The ONNX graph, fed nothing but its own carry, against ``CompactRobustPolicy`` rebuilt
    from the metadata and the student beside it, at 0.25 kg with masses x1.4: float32
    rounding of one step."""
    import onnxruntime as ort

    path = MODELS / f"{name}.onnx"
    actor, meta = student_from_robust_onnx(path)
    rb = meta["robust"]
    n = int(meta["N"])
    p = presets(n)
    keys = ("T_o", "T_o_bellows", "channels", "jump_limit", "T_i", "gate", "w_max", "p_ee",
            "p_goal", "safety", "safety_margin", "brake_accel", "safety_gain")
    cp = CompactRobustPolicy(actor, p, rb["student_obs_dim"], **{k: rb[k] for k in keys}).eval()
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    B = 4
    env = HybridArmEnv(p.replace(payload=0.25, mass_scale=1.4), batch_size=B, seed=7,
                       **meta["obs_options"])
    td = env.reset()
    c_onnx = np.zeros((B, meta["carry_dim"]), np.float32)
    gap = d_max = 0.0
    for _ in range(60):
        obs = td["observation"]
        a, c_next = sess.run(None, {"observation": obs.numpy(), "carry": c_onnx})
        with torch.no_grad():
            a_py, c_py = cp(obs, torch.from_numpy(c_onnx))
        gap = max(gap, float(np.abs(a - a_py.numpy()).max()))
        assert np.allclose(c_next, c_py.numpy(), rtol=1e-4, atol=1e-5)
        d_max = max(d_max, float(np.abs(c_next[:, :2 * n]).max()))
        c_onnx = c_next
        td = td.clone()
        td["action"] = torch.from_numpy(a)
        td = env.step(td)["next"]
    assert d_max > 0.02  # the load is being estimated (normalized)
    assert gap < 1e-4, gap


def test_fast_runtime_refuses_an_endpoint_file_in_one_line():
    with pytest.raises(ValueError, match="observer=step") as e:
        FastRobustPolicy(MODELS / "n2_robust_student.onnx")
    assert "\n" not in str(e.value)


def test_an_endpoint_file_needs_its_student_beside_it(tmp_path):
    import shutil

    shutil.copy(MODELS / "n2_robust_student.onnx", tmp_path / "r.onnx")
    with pytest.raises(ValueError, match="not beside it"):
        student_from_robust_onnx(tmp_path / "r.onnx")
    (tmp_path / "n2_dagger_student_small.onnx").write_bytes(b"not the student")
    with pytest.raises(ValueError, match="sha256"):
        student_from_robust_onnx(tmp_path / "r.onnx")


def test_bad_settings_are_refused_before_any_work():
    p = presets(2)
    actor = _student()
    for kw, word in (({"safety_margin": -0.1}, "safety_margin"), ({"brake_accel": 0}, "brake"),
                     ({"T_o": 0.001}, "T_o"), ({"channels": "bellows"}, "channels")):
        with pytest.raises(ValueError, match=word):
            CompactRobustPolicy(actor, p, actor.obs_dim, **kw)


@pytest.mark.parametrize("n", [1, 2])
def test_export_writes_a_compact_graph_that_loads_and_runs_in_the_protocol(tmp_path, n):
    from hybridrl.eval.protocol import PolicyAdapter, evaluate
    from hybridrl.policy import export, load_policy
    from hybridrl.robust import export_robust

    actor = _student(n)
    export(actor, tmp_path / "student", {"N": n, "task": "raw", "obs_options": {}})
    out = export_robust(tmp_path / "student.onnx", tmp_path / "robust")
    assert len(onnx.load(out["onnx"]).graph.node) <= 60
    lo, lt = load_policy(out["onnx"]), load_policy(out["pt2"])
    assert lo.stateful and lo.carry_dim == carry_dim(n) == lt.carry_dim
    env = HybridArmEnv(presets(n).replace(payload=0.2), batch_size=3, seed=4, obs_state=True)
    td = env.reset()
    c0, c1 = lo.initial_carry(3), lt.initial_carry(3)
    for _ in range(15):
        c_prev = c0
        a0, c0 = lo(td["observation"], c_prev)
        a1, c1 = lt(td["observation"], c1)
        assert torch.allclose(a0, a1, atol=1e-5) and torch.allclose(c0, c1, rtol=1e-4, atol=1e-5)
        # one arm's call (batch 1: the bound, batch-fixed session) is the batched call's row
        a_one, c_one = lo(td["observation"][:1], c_prev[:1])
        assert torch.allclose(a_one, a0[:1], atol=1e-6) and torch.allclose(c_one, c0[:1],
                                                                          atol=1e-6)
        td = td.clone()
        td["action"] = a0
        td = env.step(td)["next"]
    r = evaluate(PolicyAdapter(lo), presets(n), episodes=3, seed=1000, max_steps=10,
                 env_kwargs={"obs_state": True})
    assert r.episodes == 3
