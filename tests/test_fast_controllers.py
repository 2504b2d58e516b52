"""The controllers' batch-1 path on Python floats against their torch path.

``PressureCommanding.act`` runs one float64 CPU rollout on floats (``commands_floats`` and the
float forms of the estimator, the pressure loops and the model terms); these tests hold it to
the torch path (``fast=False``) in closed loop: the same actions to 1e-9 relative through a jump
that saturates every output (anti-windup), a ramp (reference velocity), a reset and the first
call of each episode.  The states come from the plant at 5 integrator substeps per 5 ms step
(the nominal 20 cost four times as much; the controllers keep the nominal model).
"""

import dataclasses

import pytest
import torch

from hybridrl.plant import presets, step
from hybridrl.plant.dynamics import gravity, split_state
from hybridrl.plant.linearize import equilibrium_state, holding_inputs
from hybridrl.teachers.closedloop import run_closed_loop
from hybridrl.teachers.lqr import LQR, reference_velocity
from hybridrl.teachers.pid import DecoupledPID, batched_gains
from hybridrl.teachers.references import reference

D = torch.float64
RTOL = 1e-9


def _plant(p):
    return dataclasses.replace(p, substeps=5, rigid_every=5)


def _home(p):
    return equilibrium_state(p, torch.tensor([[0.0, p.L_rest] * p.n], dtype=D))[0]


def _schedule(p, steps: int) -> torch.Tensor:
    """Targets [steps, 1, 2N]: a far jump that saturates the outputs (the PID's integrators run
    into their anti-windup limits), then the single_target ramp from home, then a jump home."""
    far = torch.tensor([[0.8, 0.076] * p.n], dtype=D)
    home = torch.tensor([[0.0, p.L_rest] * p.n], dtype=D)
    third = steps // 3
    ramp = reference(p, "single_target")[:third]
    return torch.cat([far.expand(third, -1), ramp, home.expand(steps - 2 * third, -1)]).unsqueeze(1)


def _assert_close(a, b, what):
    """|a - b| <= RTOL (|b| + a scale per channel): relative, with round-off near zero."""
    scale = b.abs().amax(0, keepdim=True) + 1e-300
    err = ((a - b).abs() / (b.abs() + 1e-3 * scale)).max()
    assert err <= RTOL, f"{what}: relative difference {float(err):.3e}"


def _shadow(make, p, steps=150, episodes=2):
    """Closed loop on the torch path's actions; the fast controller sees the same x and target
    every step.  Returns both controllers and how many calls took the float path."""
    torch_ctrl, fast_ctrl = make(p, fast=False), make(p, fast=True)
    calls = {"floats": 0}
    inner = fast_ctrl.commands_floats

    def counted(x, t):
        calls["floats"] += 1
        return inner(x, t)

    fast_ctrl.commands_floats = counted
    targets, plant = _schedule(p, steps), _plant(p)
    for ep in range(episodes):
        x = _home(p)
        torch_ctrl.reset(1)
        fast_ctrl.reset(1)
        us_t, us_f, taus, Ps = [], [], [], []
        for k in range(steps):
            u_t = torch_ctrl.act(x, targets[k])
            u_f = fast_ctrl.act(x, targets[k])
            assert u_f.shape == u_t.shape == (1, p.nq) and u_f.dtype == D
            us_t.append(u_t)
            us_f.append(u_f)
            taus.append((fast_ctrl.last_tau, torch_ctrl.last_tau))
            Ps.append((fast_ctrl.last_P_cmd, torch_ctrl.last_P_cmd))
            if k == 0:  # the first call of an episode on its own (bumpless start, no q_d')
                _assert_close(u_f, u_t, f"episode {ep}, first call")
            x = step(plant, x, u_t)
        assert torch.isfinite(x).all()
        _assert_close(torch.cat(us_f), torch.cat(us_t), f"episode {ep}, u")
        tau_f, tau_t = (torch.cat(v) for v in zip(*taus))
        P_f, P_t = (torch.cat(v) for v in zip(*Ps))
        _assert_close(tau_f, tau_t, "tau")
        _assert_close(P_f, P_t, "P_cmd")
    limited = int(((tau_t.abs() >= p.tau_max) | (P_t >= p.P_max) | (P_t <= 0)).any(-1).sum())
    return fast_ctrl, torch_ctrl, calls["floats"], limited


@pytest.mark.parametrize("n,estimator,hysteresis_comp", [
    (1, False, False), (1, True, True), (2, False, False), (2, True, False), (2, False, True),
    (2, True, True), (3, False, False), (3, True, True)])
@pytest.mark.parametrize("kind", ["pid", "lqr"])
def test_float_path_matches_torch_in_closed_loop(kind, n, estimator, hysteresis_comp):
    cls = DecoupledPID if kind == "pid" else LQR

    def make(p, fast):
        return cls(p, estimator=estimator, hysteresis_comp=hysteresis_comp, fast=fast)

    fast, slow, n_floats, limited = _shadow(make, presets(n))
    assert n_floats == 2 * 150  # every call took the float path
    if kind == "pid":
        assert limited > 0  # the anti-windup was exercised
    # the kept state agrees too and reads as tensors of the torch path's shape
    if kind == "pid":
        for name in ("I_th", "I_L"):
            _assert_close(getattr(fast, name), getattr(slow, name), name)
            assert getattr(fast, name).shape == (1, n)
    if estimator:
        _assert_close(fast.estimator.value, slow.estimator.value, "d_hat")


@pytest.mark.parametrize("make", [
    lambda p, fast: LQR(p, decoupled=True, fast=fast),
    lambda p, fast: LQR(p, pressure_loop="naive_pi", fast=fast),
    lambda p, fast: LQR(p, pressure_loop="ideal", estimator=True, fast=fast),
    lambda p, fast: DecoupledPID(p, pressure_loop="modeled", fast=fast),
    lambda p, fast: DecoupledPID(p, gains=batched_gains(p, [{"kp_th": 2.0, "ki_L": 3e7}]),
                                 fast=fast),  # one gain set as [1, N] tensors
], ids=["lqr_decoupled", "lqr_naive_pi", "lqr_ideal", "pid_modeled", "pid_tensor_gains"])
def test_float_path_other_loops_and_gains(make):
    _, _, n_floats, _ = _shadow(make, presets(3), steps=90, episodes=1)
    assert n_floats == 90


def test_independent_closed_loops_agree():
    # each path in its own closed loop (run_closed_loop records last_tau / last_P_cmd too)
    p = presets(3)
    tg = _schedule(p, 240)
    for cls in (DecoupledPID, LQR):
        out = [run_closed_loop(cls(p, estimator=True, hysteresis_comp=True, fast=f), _plant(p),
                               _home(p), tg, 240) for f in (True, False)]
        for key in ("u", "tau", "P_cmd"):
            _assert_close(out[0][key][:, 0], out[1][key][:, 0], f"{cls.__name__} {key}")
        assert (out[0]["x"] - out[1]["x"]).abs().max() <= 1e-9 * out[1]["x"].abs().max()


def test_paths_may_alternate_within_a_rollout():
    # state written by one path is read by the other (state.Kept): torch, floats, torch, ...
    p = presets(2)
    tg = _schedule(p, 90)
    for cls in (DecoupledPID, LQR):
        ref, mixed = cls(p, estimator=True, fast=False), cls(p, estimator=True)
        x = _home(p)
        for k in range(90):
            mixed.fast = (k // 7) % 2 == 1
            u_r, u_m = ref.act(x, tg[k]), mixed.act(x, tg[k])
            _assert_close(u_m, u_r, f"{cls.__name__} step {k}")
            x = step(_plant(p), x, u_r)


def test_torch_path_for_batches_float32_and_autograd():
    p = presets(2)
    c = DecoupledPID(p)
    c.commands_floats = None  # any use of the float path would fail
    x = _home(p).expand(3, -1).clone()
    t = torch.tensor([[0.1, 0.062, 0.2, 0.064]] * 3, dtype=D)
    c.reset(3)
    assert c.act(x, t).shape == (3, 4)
    c.reset(1)
    assert c.act(x[:1].float(), t[:1].float()).dtype == torch.float32
    xg = x[:1].clone().requires_grad_(True)
    c.reset(1)
    assert c.act(xg, t[:1]).requires_grad
    # several gain sets ([C, N], one per rollout of a batch of C) are not a batch-1 controller
    tuned = DecoupledPID(p, gains=batched_gains(p, [{"kp_th": 1.0}, {"kp_th": 3.0}]))
    assert not tuned.floats_ready() and not tuned._float_step(x[:1], t[:1])
    tuned.reset(2)
    assert tuned.act(x[:2], t[:2]).shape == (2, 4)


@pytest.mark.parametrize("n", [1, 2, 3, 5])
def test_float_model_terms_match_torch(n):
    p = dataclasses.replace(presets(n), payload=0.15)
    g = torch.Generator().manual_seed(n)
    q = torch.rand(16, 2 * n, dtype=D, generator=g) * 4 - 2
    q[:, 1::2] = p.L_min + (p.L_max - p.L_min) * torch.rand(16, n, dtype=D, generator=g)
    z = torch.rand(16, n, dtype=D, generator=g) * 2 - 1
    G = gravity(p, q)
    tau0, P0 = holding_inputs(p, q, z)
    for i in range(16):
        Gf = torch.tensor(gravity(p, q[i].tolist()), dtype=D)
        assert (Gf - G[i]).abs().max() <= 1e-12 * G.abs().max()
        tf, Pf = holding_inputs(p, q[i].tolist(), z[i].tolist())
        assert (torch.tensor(tf, dtype=D) - tau0[i]).abs().max() <= 1e-12 * tau0.abs().max()
        assert (torch.tensor(Pf, dtype=D) - P0[i]).abs().max() <= 1e-12 * P0.abs().max()
    x = torch.rand(6 * n, dtype=D, generator=g)
    for a, b in zip(split_state(p, x), split_state(p, x.tolist())):
        assert a.tolist() == b
    prev, cur = q[0], q[0] + torch.tensor([0.01, 1e-4] * n, dtype=D)  # a ramp, then a jump
    for t_prev, t in ((prev, cur), (cur, q[1])):
        assert reference_velocity(t_prev.tolist(), t.tolist(), 0.005) == \
            reference_velocity(t_prev, t, 0.005).tolist()
