"""Robust students (issue 21): the env's conditions (a payload picked up during the motion,
sensor noise, the measured state in the observation), the student composed with the
disturbance observer as one stateful policy, its exports, and the committed files in closed loop
against the Python composition."""

from pathlib import Path

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from hybridrl.envs import HybridArmEnv
from hybridrl.envs.goal_env import SENSOR_NOISE
from hybridrl.eval.protocol import PolicyAdapter, evaluate
from hybridrl.plant import presets
from hybridrl.policy import StudentActor, load_policy
from hybridrl.robust import (FastRobustPolicy, RobustPolicy, carry_dim, carry_layout,
                             export_robust, student_from_robust_onnx)
from hybridrl.teachers.observer import DisturbanceObserver

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[1]
MODELS = ROOT / "models"


def _roll(env, actions):
    """Step ``env`` from its reset with the given actions [T, B, 2N] -> (states, observations)."""
    td = env.reset()
    xs, obs = [], []
    for a in actions:
        td = td.clone()
        td["action"] = a
        td = env.step(td)["next"]
        xs.append(td["state"].clone())
        obs.append(td["observation"].clone())
    return torch.stack(xs), torch.stack(obs)


# ----------------------------------------------------------------------------------------------
# the env's conditions
# ----------------------------------------------------------------------------------------------
def test_env_options_pass_check_env_specs_and_lay_out_x_meas():
    env = HybridArmEnv(presets(2).replace(payload=0.25), batch_size=3, seed=0, obs_state=True,
                       sensor_noise=1.0, payload_step=5)
    check_env_specs(env)
    lay, td = env.obs_layout, env.reset()
    assert lay["x_meas"] == slice(14, 24) and td["observation"].shape == (3, 24)
    m = td["observation"][:, lay["x_meas"]].unflatten(-1, (2, 5))
    x = td["state"].unflatten(-1, (2, 6))
    # the measured state is the state within the noise model (quantized angle and length)
    assert (m[..., 0] - x[..., 0]).abs().max() <= SENSOR_NOISE["theta_lsb"] / 2 + 1e-9
    assert (m[..., 2] - x[..., 2]).abs().max() <= SENSOR_NOISE["L_lsb"] / 2 + 1e-9


def test_sensor_noise_changes_what_the_policy_sees_and_not_the_plant():
    p = presets(2)
    acts = 0.3 * torch.randn(30, 4, 4, generator=torch.Generator().manual_seed(0))
    x0, o0 = _roll(HybridArmEnv(p, batch_size=4, seed=3, obs_state=True), acts)
    x1, o1 = _roll(HybridArmEnv(p, batch_size=4, seed=3, obs_state=True, sensor_noise=1.0), acts)
    assert torch.equal(x0, x1)  # same plant, same goals, same actions: the same trajectory
    err = (o1 - o0).abs()
    assert err.max() > 0
    # the velocity channels carry the documented noise level (std over 30 x 4 x 2 draws)
    thd = (o1 - o0)[..., 14:].unflatten(-1, (2, 5))[..., 1]
    assert 0.5 * SENSOR_NOISE["theta_dot_std"] < thd.std() < 1.5 * SENSOR_NOISE["theta_dot_std"]


def test_payload_step_attaches_the_load_at_step_k():
    p = presets(2)
    acts = torch.zeros(12, 2, 4)
    x_free, _ = _roll(HybridArmEnv(p, batch_size=2, seed=1), acts)
    x_late, _ = _roll(HybridArmEnv(p.replace(payload=0.25), batch_size=2, seed=1,
                                   payload_step=6), acts)
    x_load, _ = _roll(HybridArmEnv(p.replace(payload=0.25), batch_size=2, seed=1), acts)
    # steps 0..5 (the transitions out of steps 0..5) on the unloaded plant, then loaded
    assert torch.equal(x_late[:6], x_free[:6])
    assert (x_late[6:] - x_free[6:]).abs().max() > 1e-4
    assert (x_load[0] - x_free[0]).abs().max() > 1e-6  # loaded from the start differs at once


@pytest.mark.parametrize("kw, word", [({"payload_step": -1}, "payload_step"),
                                      ({"payload_step": 1.5}, "payload_step"),
                                      ({"sensor_noise": -0.1}, "sensor_noise"),
                                      ({"sensor_noise": float("nan")}, "sensor_noise"),
                                      ({"sensor_noise": 1.0, "history": 3}, "history")])
def test_bad_condition_values_are_refused(kw, word):
    with pytest.raises(ValueError, match=word):
        HybridArmEnv(2, batch_size=1, **kw)


# ----------------------------------------------------------------------------------------------
# the composition
# ----------------------------------------------------------------------------------------------
def _student(n=2, seed=0):
    torch.manual_seed(seed)
    return StudentActor(4 * n + 6, n, widths=[32]).eval()


def test_carry_layout_covers_the_carry():
    for n in (1, 2, 3):
        lay = carry_layout(n)
        assert sorted(v for ab in lay.values() for v in range(*ab)) == list(range(carry_dim(n)))


def test_robust_policy_is_the_student_inside_the_teachers_observer():
    """Against the composition of the probe: ``DisturbanceObserver`` (float64) on the measured
    state, the student's commands corrected by its estimate, the valve flow of the env's inner
    loop as the applied input; in closed loop at 0.25 kg (the observer acting)."""
    from hybridrl.actions import action_to_commands, commands_to_action
    from hybridrl.plant.chamber import feedback_linearizing_flow

    p = presets(2)
    actor = _student()
    # the observer alone (T_i = 0): the goal integrator is tested below
    rp = RobustPolicy(actor, p, actor.obs_dim, T_i=0.0, dtype=torch.float64).eval()
    dob = DisturbanceObserver(p, T_o=rp.T_o, T_o_bellows=rp.T_o_bellows)
    env = HybridArmEnv(p.replace(payload=0.25), batch_size=4, seed=2, obs_state=True)
    td = env.reset()
    carry = torch.zeros(4, rp.carry_dim, dtype=torch.float64)
    dob.reset(4)
    u_prev, gap, d_max = None, 0.0, 0.0
    for _ in range(60):
        obs = td["observation"]
        with torch.no_grad():
            a, carry = rp(obs, carry)
        x = td["state"].double()
        d = dob.update(x, u_prev)
        with torch.no_grad():
            tau, P_cmd = action_to_commands(p, actor(obs[:, :14]).double())
        a_ref = commands_to_action(p, tau - d[:, 0::2], P_cmd - d[:, 1::2] / p.area)
        tau_c, P_c = action_to_commands(p, a_ref)
        s = x.unflatten(-1, (2, 6))
        mdot = feedback_linearizing_flow(p, s[..., 2], s[..., 3], s[..., 4], P_c, env.lambda_P)
        u_prev = torch.stack([tau_c, mdot], -1).flatten(-2)
        gap = max(gap, float((a.double() - a_ref).abs().max()))
        d_max = max(d_max, float(d.abs().max()))
        td = td.clone()
        td["action"] = a_ref.float()
        td = env.step(td)["next"]
    assert d_max > 0.05  # the observer is estimating the load
    # float64 both; what differs is z: the probe's observer reads the plant's own, the policy
    # estimates it by one exact eq. (3) update over the step's twist (the plant's 20 substeps
    # follow the path); 3.6e-4 here, 1.8 mN m of torque
    assert gap < 1e-3, gap


def test_goal_integrator_shifts_the_goal_inside_the_gate_only():
    """The student sees p_goal + w, w integrating p_goal - p_ee at dt / T_i within the gate,
    bounded by w_max, reset to 0 outside it."""
    p = presets(2)
    seen = []

    class Probe(torch.nn.Module):  # records what the student sees, acts zero
        def forward(self, o):
            seen.append(o.clone())
            return torch.zeros(o.shape[0], 4)

    rp = RobustPolicy(Probe(), p, 14, T_i=0.1, gate=0.03, w_max=0.004).eval()
    obs = torch.zeros(2, 24)
    obs[:, 11] = torch.tensor([0.02, 0.05])  # goal 20 mm (inside the gate) / 50 mm (outside)
    carry = torch.zeros(2, rp.carry_dim)
    w_at = slice(*carry_layout(2)["w_goal"])
    for k in range(1, 5):
        _, carry = rp(obs, carry)
        shift = min(k * 0.005 / 0.1 * 0.02, 0.004)  # 1 mm per step, bounded at 4 mm
        assert torch.allclose(carry[0, w_at], torch.tensor([shift, 0.0, 0.0]), atol=1e-7)
        assert torch.equal(carry[1, w_at], torch.zeros(3))
        assert torch.allclose(seen[-1][0, 11], torch.tensor(0.02 + shift), atol=1e-7)
        assert torch.equal(seen[-1][1], obs[1, :14])  # outside the gate: the observation as is
    carry[:, w_at] = 0.003
    _, carry = rp(obs, carry)
    assert torch.equal(carry[1, w_at], torch.zeros(3))  # a shift outside the gate is reset
    assert torch.allclose(carry[0, w_at], torch.tensor([0.004, 0.003, 0.003]), atol=1e-7)


def test_exported_program_matches_the_module_and_loads_as_a_stateful_policy(tmp_path,
                                                                           monkeypatch):
    # N = 1 and an observer model of 2 substeps: the same code path as the committed files'
    # (N = 2, 3, 20 substeps, checked above) at a tenth of torch.export's tracing time
    import hybridrl.plant

    p1 = presets(1).replace(substeps=2, rigid_every=1)
    monkeypatch.setattr(hybridrl.plant, "presets", lambda n: p1)
    actor = _student(n=1)
    path = tmp_path / "student.onnx"
    from hybridrl.policy import export

    export(actor, tmp_path / "student", {"N": 1, "task": "raw", "obs_options": {}})
    out = export_robust(path, tmp_path / "robust", onnx=False, observer="step")
    lp = load_policy(out["pt2"])
    assert lp.stateful and lp.carry_dim == carry_dim(1)
    assert lp.metadata["obs_options"]["obs_state"] is True
    rp = RobustPolicy(actor, p1, actor.obs_dim).eval()
    env = HybridArmEnv(presets(1).replace(payload=0.2), batch_size=3, seed=4, obs_state=True)
    td = env.reset()
    c0 = c1 = lp.initial_carry(3)
    for _ in range(20):
        with torch.no_grad():
            a0, c0 = rp(td["observation"], c0)
        a1, c1 = lp(td["observation"], c1)
        assert torch.allclose(a0, a1, atol=1e-6) and torch.allclose(c0, c1, rtol=1e-5, atol=1e-6)
        td = td.clone()
        td["action"] = a0
        td = env.step(td)["next"]
    with pytest.raises(ValueError, match="stateful"):
        lp(td["observation"])
    # the protocol runs it (carry zeroed at reset)
    r = evaluate(PolicyAdapter(lp), presets(1), episodes=3, seed=1000, max_steps=10,
                 env_kwargs={"obs_state": True})
    assert r.episodes == 3


# ----------------------------------------------------------------------------------------------
# the committed robust students: the ONNX graph alone in closed loop
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["n2_robust_student_step", "n3_widened_robust_student_step"])
def test_committed_step_onnx_alone_in_closed_loop_matches_the_python_composition(name):
    """The step-observer files (the robust students before issue 31's compact graph, kept for
    reference and for the numba runtime): graph, Python composition and FastRobustPolicy."""
    import onnxruntime as ort

    path = MODELS / f"{name}.onnx"
    actor, meta = student_from_robust_onnx(path)
    rb = meta["robust"]
    n = int(meta["N"])
    p = presets(n)
    rp = RobustPolicy(actor, p, rb["student_obs_dim"], T_o=rb["T_o"],
                      T_o_bellows=rb["T_o_bellows"], lambda_P=rb["lambda_P"],
                      channels=rb["channels"], jump_limit=rb["jump_limit"], T_i=rb["T_i"],
                      gate=rb["gate"], w_max=rb["w_max"], p_ee=rb["p_ee"],
                      p_goal=rb["p_goal"]).eval()
    fast = FastRobustPolicy(path)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    env_kw = {k: v for k, v in meta["obs_options"].items()}
    B = 4
    env = HybridArmEnv(p.replace(payload=0.25), batch_size=B, seed=7, **env_kw)
    td = env.reset()
    c_onnx = np.zeros((B, meta["carry_dim"]), np.float32)
    c_py = torch.zeros(B, meta["carry_dim"])
    c_fast = [np.zeros(meta["carry_dim"]) for _ in range(B)]
    gap_py = gap_fast = 0.0
    d_max = 0.0
    for t in range(60):  # the estimate is up within ~20 steps
        obs = td["observation"]
        a, c_onnx = sess.run(None, {"observation": obs.numpy(), "carry": c_onnx})
        with torch.no_grad():
            a_py, c_py = rp(obs, c_py)
        gap_py = max(gap_py, float(np.abs(a - a_py.numpy()).max()))
        for b in range(B):
            a_f, c_fast[b] = fast.step(obs[b].numpy(), c_fast[b])
            gap_fast = max(gap_fast, float(np.abs(a[b] - a_f).max()))
        d_max = max(d_max, float(np.abs(c_onnx[:, :2 * n]).max()))
        td = td.clone()
        td["action"] = torch.from_numpy(a)  # the ONNX graph's actions drive the arm
        td = env.step(td)["next"]
        c_py = torch.from_numpy(c_onnx.copy())  # one step's rounding at a time
        c_fast = [c.astype(np.float64) for c in c_onnx]
    assert d_max > 0.05  # the load is being estimated
    assert gap_py < 1e-4, gap_py  # float32 rounding of one step
    assert gap_fast < 1e-3, gap_fast  # the fast runtime's float64 observer


def test_fast_prepare_computes_ahead_without_changing_a_decision():
    """``prepare(carry_next)`` runs the observer's model step ahead; the next ``step`` with that
    carry gives the same action and carry bit for bit, and a prediction made for another carry
    is not used (the step recomputes it)."""
    path = MODELS / "n2_robust_student_step.onnx"
    fast = FastRobustPolicy(path)
    meta = fast.metadata
    env = HybridArmEnv(presets(2).replace(payload=0.25), batch_size=1, seed=11,
                       **meta["obs_options"])
    td = env.reset()
    c = np.zeros(fast.carry_dim)
    for t in range(30):
        o = td["observation"][0].numpy().astype(np.float64)
        a1, c1 = fast.step(o, c)  # the model step inside the call
        fast.prepare(c)
        a2, c2 = fast.step(o, c)  # the model step made ahead
        wrong = c.copy()
        wrong[2] += 1e-3  # another state: its prediction must not be used for c
        fast.prepare(wrong)
        a3, c3 = fast.step(o, c)
        assert np.array_equal(a1, a2) and np.array_equal(c1, c2), t
        assert np.array_equal(a1, a3) and np.array_equal(c1, c3), t
        if t > 2:
            assert not np.array_equal(fast.step(o, wrong)[0], a1)  # the carry matters
        c = c1
        td = td.clone()
        td["action"] = torch.from_numpy(a1)[None]
        td = env.step(td)["next"]
    with pytest.raises(ValueError, match="allowed: 24"):
        fast.prepare(np.zeros(5))
    with pytest.raises(ValueError, match="allowed"):
        fast.step(np.zeros(3), c)
