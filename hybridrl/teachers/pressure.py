"""Inner pressure loops: P_cmd -> valve flow mdot under a controller that commands pressure.

Every loop has ``reset(batch)``, ``flow(p, x, P_cmd) -> mdot`` and a bool attribute ``ideal``.

* ``FeedbackLinearizingLoop`` (the paper's "modeled" loop): inverts eq. (4) so that the chamber
  reads P' = lambda_P (P_cmd - P) (``plant.chamber.feedback_linearizing_flow``), lambda_P = 50 1/s.
* ``NaivePILoop``: a model-free PI on the pressure error, mdot = kp e + ki int e, with
  conditional-integration anti-windup at the flow limit +-mdot_max.  It ignores the volume term
  of eq. (4) (the piston's L' pumping) and the variation of V(L); RQ1 compares it to the others.
* ``IdealLoop`` (``ideal = True``): pressure equals its command instantly.  The closed-loop runner
  sets the plant's P := P_cmd at the start of every step; ``flow`` returns zeros, so within the
  step only the adiabatic volume term moves P.

Shapes: x [B, 6N], P_cmd [B, N] (Pa gauge, clipped to [0, P_max]) -> mdot [B, N] (kg/s).
``flow_floats(p, x, P_cmd)`` is the same flow for one rollout as lists of floats (x: 6N, P_cmd:
N), the controllers' batch-1 path (``PressureCommanding``).
"""

from __future__ import annotations

import torch

from ..plant.arrays import clip, xp
from ..plant.chamber import feedback_linearizing_flow
from ..plant.dynamics import split_state
from ..plant.params import ArmParams
from .estimator import DisturbanceEstimator
from .state import Kept, floats, row


def _clip_cmd(p: ArmParams, P_cmd: torch.Tensor) -> torch.Tensor:
    return clip(P_cmd, 0.0, p.P_max)


class FeedbackLinearizingLoop:
    """Modeled loop: mdot = [V lambda_P (P_cmd - P) + kappa (P + P_atm) A L'] / (kappa RgT), eq. (4).

    Saturated at +-mdot_max; where it is not saturated, P' = lambda_P (P_cmd - P) exactly in the
    continuous model (first-order convergence at rate lambda_P).
    """

    ideal = False

    def __init__(self, lambda_P: float = 50.0):
        if not lambda_P > 0:
            raise ValueError(f"lambda_P={lambda_P!r} must be > 0 (1/s)")
        self.lambda_P = float(lambda_P)

    def reset(self, batch: int) -> None:
        pass

    def flow(self, p: ArmParams, x: torch.Tensor, P_cmd: torch.Tensor) -> torch.Tensor:
        """x: [B, 6N], P_cmd: [B, N] -> mdot [B, N]."""
        q, qd, P, _ = split_state(p, x)
        return feedback_linearizing_flow(p, q[..., 1::2], qd[..., 1::2], P, _clip_cmd(p, P_cmd),
                                         self.lambda_P)

    def flow_floats(self, p: ArmParams, x: list, P_cmd: list) -> list:
        """``flow`` for one rollout: x 6N floats, P_cmd N floats -> mdot N floats."""
        q, qd, P, _ = split_state(p, x)
        return [feedback_linearizing_flow(p, L, Ld, P_i, _clip_cmd(p, c), self.lambda_P)
                for L, Ld, P_i, c in zip(q[1::2], qd[1::2], P, P_cmd)]


class NaivePILoop:
    """PI on the pressure error e = P_cmd - P: mdot = kp e + ki I, I' = e (discrete, step dt).

    Anti-windup by conditional integration: the integrator is frozen on a channel whose
    unsaturated output lies beyond +-mdot_max and whose error pushes it further out.  The
    integrator is also clipped so that ki |I| <= mdot_max (it alone can never demand more than
    the valve's full flow).

    Default gains (units kg/(s Pa) and kg/(s^2 Pa)): kp = 1e-7, ki = 1e-6.  With the chamber
    gain kappa RgT / V ~ 5.0e8 Pa/kg at the home length, the loop on the pure-integrator chamber
    has characteristic polynomial s^2 + 50 s + 500 (poles -11 and -39 1/s): the same nominal
    bandwidth as the modeled loop's lambda_P = 50 1/s, but no compensation of the L' term.
    """

    ideal = False
    I = Kept()  # the integrators: a tensor [B, N], or a list on the batch-1 path (``state``)

    def __init__(self, kp: float = 1e-7, ki: float = 1e-6, dt: float = 0.005):
        if not (kp >= 0 and ki >= 0 and dt > 0):
            raise ValueError(f"need kp >= 0, ki >= 0, dt > 0; got kp={kp!r}, ki={ki!r}, dt={dt!r}")
        self.kp, self.ki, self.dt = float(kp), float(ki), float(dt)
        self.I = None

    def reset(self, batch: int) -> None:
        self.I = None

    def flow(self, p: ArmParams, x: torch.Tensor, P_cmd: torch.Tensor) -> torch.Tensor:
        """x: [B, 6N], P_cmd: [B, N] -> mdot [B, N]."""
        _, _, P, _ = split_state(p, x)
        e = _clip_cmd(p, P_cmd) - P
        if self.I is None or self.I.shape != e.shape:
            self.I = torch.zeros_like(e)
        self.I, mdot = self._pi(p, e, self.I)
        return mdot

    def flow_floats(self, p: ArmParams, x: list, P_cmd: list) -> list:
        """``flow`` for one rollout: x 6N floats, P_cmd N floats -> mdot N floats."""
        _, _, P, _ = split_state(p, x)
        I = floats(self, "I")
        if I is None or len(I) != p.n:
            I = [0.0] * p.n
        out = [self._pi(p, _clip_cmd(p, c) - P_i, I_i) for c, P_i, I_i in zip(P_cmd, P, I)]
        self.I = [I_i for I_i, _ in out]
        return [m for _, m in out]

    def _pi(self, p: ArmParams, e, I):
        """One step of the PI with conditional integration (class docstring) -> (I, mdot)."""
        I_new = I + self.dt * e
        if self.ki > 0:
            lim = p.mdot_max / self.ki
            I_new = clip(I_new, -lim, lim)
        m_try = self.kp * e + self.ki * I_new
        wind = ((m_try > p.mdot_max) & (e > 0)) | ((m_try < -p.mdot_max) & (e < 0))
        I = xp(e).where(wind, I, I_new)
        return I, clip(self.kp * e + self.ki * I, -p.mdot_max, p.mdot_max)


class IdealLoop:
    """P = P_cmd instantly: the runner writes P := P_cmd before each step; the flow is zero."""

    ideal = True

    def reset(self, batch: int) -> None:
        pass

    def flow(self, p: ArmParams, x: torch.Tensor, P_cmd: torch.Tensor) -> torch.Tensor:
        """x: [B, 6N], P_cmd: [B, N] -> zeros [B, N]."""
        return torch.zeros_like(P_cmd)

    def flow_floats(self, p: ArmParams, x: list, P_cmd: list) -> list:
        """``flow`` for one rollout: N zeros."""
        return [0.0] * len(P_cmd)


PRESSURE_LOOPS = {"modeled": FeedbackLinearizingLoop, "naive_pi": NaivePILoop, "ideal": IdealLoop}
_FLOAT_LOOPS = tuple(PRESSURE_LOOPS.values())  # the loops with a ``flow_floats`` (exact types)


def make_pressure_loop(name: str, **kwargs):
    """Build a loop by name: "modeled" | "naive_pi" | "ideal" (kwargs go to its constructor)."""
    if name not in PRESSURE_LOOPS:
        raise ValueError(f"unknown pressure loop {name!r}; allowed: {sorted(PRESSURE_LOOPS)}")
    return PRESSURE_LOOPS[name](**kwargs)


def resolve_pressure_loop(loop):
    """A loop object, or a name for ``make_pressure_loop`` (None -> "modeled")."""
    if loop is None:
        return FeedbackLinearizingLoop()
    if isinstance(loop, str):
        return make_pressure_loop(loop)
    if not (hasattr(loop, "flow") and hasattr(loop, "reset") and hasattr(loop, "ideal")):
        raise TypeError(f"pressure_loop {loop!r} lacks reset/flow/ideal")
    return loop


class PressureCommanding:
    """Shared tail of controllers that output (tau, P_cmd): saturation, inner loop, action map.

    Subclasses implement ``commands(x, target) -> (tau [B, N], P_cmd [B, N])``; ``act`` saturates
    them (|tau| <= tau_max, 0 <= P_cmd <= P_max), stores ``last_tau``/``last_P_cmd`` and returns
    u = [tau, mdot] with mdot from the inner loop; ``act_normalized`` maps the same commands
    through ``hybridrl.actions.commands_to_action``.

    **Batch one.**  A torch op costs microseconds of dispatch, and one step of these controllers
    is some hundred of them.  When ``fast`` is true (the default) and a call is one float64 CPU
    rollout without autograd (x [1, 6N], target [1, 2N]), ``act`` runs the step on Python floats
    instead: the subclass's ``commands_floats`` (the same law, channel by channel) with the same
    estimator, loop and model functions, which take floats.  Its actions equal the torch path's
    to round-off (tests/test_fast_controllers.py).  The state (integrators, previous target,
    d_hat, ``last_tau``/``last_P_cmd``) is kept in the same attributes (``state.Kept``), so the
    paths may alternate.  Every other call (B > 1, float32, CUDA, autograd, an estimator or
    loop of another class, ``fast=False``) takes the torch path, which is unchanged.
    """

    p = None
    pressure_loop = None
    estimator = None
    last_tau = Kept()
    last_P_cmd = Kept()
    fast = True

    def act(self, x: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """x: [B, 6N], target: [B, 2N] -> u [B, 2N] = [tau_i, mdot_i]."""
        p = self.p
        if x.shape[-1] != p.nx or target.shape[-1] != p.nq:
            raise ValueError(f"need x [B, {p.nx}] and target [B, {p.nq}], got {tuple(x.shape)} "
                             f"and {tuple(target.shape)}")
        if self._float_step(x, target):
            return self._act_floats(x.tolist()[0], target.tolist()[0])
        tau, P_cmd = self.commands(x, target.to(x.dtype))
        tau = tau.clamp(-p.tau_max, p.tau_max)
        P_cmd = P_cmd.clamp(0.0, p.P_max)
        self.last_tau, self.last_P_cmd = tau, P_cmd
        mdot = self.pressure_loop.flow(p, x, P_cmd)
        return torch.stack([tau, mdot], -1).flatten(-2)

    def _act_floats(self, x: list, target: list) -> torch.Tensor:
        """``act`` on the batch-1 path: x 6N floats, target 2N floats -> u [1, 2N]."""
        p = self.p
        tau, P_cmd = self.commands_floats(x, target)
        tau = [clip(t, -p.tau_max, p.tau_max) for t in tau]
        P_cmd = [clip(c, 0.0, p.P_max) for c in P_cmd]
        self.last_tau, self.last_P_cmd = tau, P_cmd
        mdot = self.pressure_loop.flow_floats(p, x, P_cmd)
        return row([v for pair in zip(tau, mdot) for v in pair])

    def _float_step(self, x: torch.Tensor, target: torch.Tensor) -> bool:
        """Whether this call takes the batch-1 path (class docstring)."""
        return (self.fast and x.ndim == 2 and x.shape[0] == 1 and target.ndim == 2
                and target.shape[0] == 1 and x.dtype is torch.float64
                and target.is_floating_point() and x.is_cpu and target.is_cpu
                and not (x.requires_grad or target.requires_grad)
                and type(self.pressure_loop) in _FLOAT_LOOPS
                and type(self.estimator) is DisturbanceEstimator and self.floats_ready())

    def floats_ready(self) -> bool:
        """Whether the controller's own settings allow the batch-1 path (subclasses refine)."""
        return hasattr(self, "commands_floats")

    def act_normalized(self, x: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Normalized action [B, 2N] = commands_to_action(tau, P_cmd) of this step's commands."""
        from ..actions import commands_to_action
        self.act(x, target)
        return commands_to_action(self.p, self.last_tau, self.last_P_cmd)
