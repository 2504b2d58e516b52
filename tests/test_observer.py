"""The model-based disturbance observer and the payload rejection of the N = 2 MPC teacher.

Short closed-form and single-episode checks (a few seconds): the observer reads zero on the
nominal plant, converges to the payload's gravity at a static equilibrium of the loaded plant,
and the MPC with it holds a pitch posture under a 0.25 kg tip load that the paper's MPC (no
observer) lets sag by about 0.2 rad (docs/model.md, "Payload rejection").
"""

from __future__ import annotations

import pytest
import torch

from hybridrl.plant import gravity, presets, step
from hybridrl.plant.linearize import equilibrium_state
from hybridrl.teachers.goal_teacher import make_controller
from hybridrl.teachers.observer import DisturbanceObserver

torch.set_num_threads(1)

P2 = presets(2)
# a bent N = 2 posture [theta_1, L_1, theta_2, L_2] (rad, m): the pitch joint carries the tip
# 0.8 rad from upright, where a 0.25 kg tip load adds 0.31 N m of gravity torque
Q_BENT = torch.tensor([[0.5, 0.065, 0.8, 0.075]], dtype=torch.float64)


def _run_observer(p_plant, x, u, steps):
    # both filters at 10 ms so that 60 steps are 30 time constants (the fixed point, the
    # estimate at rest, does not depend on the filter gains)
    obs = DisturbanceObserver(P2, T_o=0.01, T_o_bellows=0.01)
    obs.reset(x.shape[0])
    u_prev = None
    for _ in range(steps):
        d = obs.update(x, u_prev)
        x = step(p_plant, x, u)
        u_prev = u
    return obs.update(x, u_prev), x


def test_observer_reads_zero_on_the_nominal_plant():
    # a moving, non-equilibrium state under a constant input: the nominal model explains it
    x, u = equilibrium_state(P2, Q_BENT)
    s = x.clone().unflatten(-1, (2, 6))
    s[..., 1] += torch.tensor([0.4, -0.6], dtype=torch.float64)  # theta' (rad/s)
    s[..., 3] += torch.tensor([0.01, -0.02], dtype=torch.float64)  # L' (m/s)
    u = u + torch.tensor([[0.2, 1e-4, -0.3, -2e-4]], dtype=torch.float64)
    d, _ = _run_observer(P2, s.flatten(-2), u, 40)
    assert d.abs().max() < 1e-9


def test_observer_converges_to_the_payload_gravity_at_rest():
    pl = presets(2, payload=0.25)
    x, u = equilibrium_state(pl, Q_BENT)  # the loaded plant at rest, held by its own inputs
    d, x_end = _run_observer(pl, x, u, 60)  # 0.3 s = 30 filter time constants
    true = gravity(P2, Q_BENT) - gravity(pl, Q_BENT)  # the load the nominal model misses
    assert torch.allclose(x_end, x, atol=1e-9)  # still at rest: a pure estimation check
    assert true[0, 2] == pytest.approx(0.306, abs=0.01)  # N m on the pitch joint
    assert torch.allclose(d, true, rtol=0.02, atol=2e-3)


def _hold(observer: bool, payload: float = 0.25, steps: int = 100):
    """The teacher's MPC holding Q_BENT on the loaded plant from the nominal equilibrium;
    -> the pitch error (rad) at the end."""
    pl = presets(2, payload=payload)
    c = make_controller(P2, {"observer": observer})
    c.reset(1)
    x, _ = equilibrium_state(P2, Q_BENT)
    for _ in range(steps):
        x = step(pl, x, c.act(x, Q_BENT))
    return float(x[0, 6] - Q_BENT[0, 2])


def test_mpc_with_observer_holds_a_tip_payload():
    err_obs = _hold(True)
    err_paper = _hold(False)
    assert abs(err_paper) > 0.1  # the paper's MPC: the pitch joint sags (about 0.19 rad)
    assert abs(err_obs) < 0.01  # with the observer: offset-free


def test_observer_arguments_are_checked():
    with pytest.raises(ValueError, match="T_o"):
        DisturbanceObserver(P2, T_o=0.0)
    with pytest.raises(ValueError, match="T_o_bellows"):
        DisturbanceObserver(P2, T_o_bellows=0.001)  # below one control step
    with pytest.raises(ValueError, match="channels"):
        DisturbanceObserver(P2, channels="bellows")
    with pytest.raises(ValueError, match=r"x must be \[B, 12\]"):
        DisturbanceObserver(P2).update(torch.zeros(1, 5, dtype=torch.float64), None)
