"""The batched goal-reaching environment (paper, "Learning a Real-Time Policy").

``HybridArmEnv`` is a TorchRL ``EnvBase`` whose ``_step`` is stateless: the plant state, the goal
and the episode counters travel in the tensordict (keys below), the physical parameters live in
the env's ``ArmParams``, and all ``B`` envs of the batch step in one call of
``hybridrl.plant.step``.  Specs are written once, in ``_make_specs``.
"""

from __future__ import annotations

import math
from functools import partial

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data.tensor_specs import Bounded, Categorical, Composite, Unbounded
from torchrl.envs.common import EnvBase

from ..actions import action_to_commands
from ..plant.chamber import feedback_linearizing_flow
from ..plant.integrate import compiled_step, step as plant_step
from ..plant.kinematics import (collision_potential, collision_report, forward_kinematics,
                                max_reach)
from ..layouts import StateLayout
from ..plant.linearize import equilibrium_state
from ..plant.params import ArmParams, presets
from .goals import UniformGoalSampler
from ..layouts import ObsLayout

ACTION_MODES = ("normalized", "raw")
PRESSURE_MODELS = ("dynamic", "ideal")

# Keys of the tensordicts the env reads and writes (flags and counters are [B, 1]).
OBS, ACHIEVED, DESIRED, STATE, GOAL_Q = "observation", "achieved_goal", "desired_goal", "state", "goal_q"
EPISODE_STEP, IN_TOL, U = "episode_step", "in_tol_steps", "u"
HISTORY = "obs_history"  # [B, (H - 1) s, F]: past frames, newest first (only when history > 1)
INFO_FLAGS = ("settled", "collision", "collision_adjacent", "collision_non_adjacent", "diverged")
DIST = "dist"


# The measured-state noise model at ``sensor_noise=1`` (S scales every entry; S = 0: exact
# measurements).  Values for hardware of this class (docs/model.md, "Sensor noise"):
#  * theta: 14-bit absolute magnetic joint encoder (AS5048A class), quantized to 2 pi / 2^14;
#  * theta_dot: the velocity an encoder difference over one 5 ms step gives, whose error is the
#    difference of two uniform quantization errors (std Delta_theta / (dt sqrt 6) = 0.031 rad/s),
#    as white Gaussian noise;
#  * L: a 12-bit reading of the 25 mm stroke (linear potentiometer / magnetic linear encoder),
#    quantized to 25 mm / 2^12 = 6.1 um;  L_dot: its one-step difference, 0.5 mm/s std;
#  * P: a 100 kPa-range piezoresistive gauge sensor (Honeywell ABP class), 0.1 % of its span
#    (100 Pa) white noise.
# The Bouc-Wen state z is not measured (no observation carries it).
SENSOR_NOISE = {"theta_lsb": 2 * math.pi / 2**14, "theta_dot_std": 0.031,
                "L_lsb": 0.025 / 2**12, "L_dot_std": 5e-4, "P_std": 100.0}


def default_state_bounds(p: ArmParams) -> dict:
    """Physical bounds beyond which a state counts as diverged (SI units).

    * ``theta_dot``: 1000 rad/s, four times the no-load terminal speed tau_max / damp_theta of a
      joint (250 rad/s with the nominal 0.02 N m s/rad);
    * ``L_dot``: 20 m/s (the stroke is 25 mm; the end stops remove velocity into them);
    * ``P``: gauge pressure in [-P_atm, 10 P_max] (500 kPa nominal: a chamber far above its
      rating has burst; raw mass-flow commands reach it through pressure runaway);
    * ``z``: |z| <= 1.5 (Bouc-Wen keeps |z| <= 1; beyond it the state is corrupt);
    * ``L``: the extension box [L_min, L_max] widened by 1 mm (the integrator clips to it).
    """
    return {"theta_dot": 1000.0, "L_dot": 20.0, "P_lo": -p.P_atm, "P_hi": 10.0 * p.P_max,
            "z": 1.5, "L_lo": p.L_min - 1e-3, "L_hi": p.L_max + 1e-3}


class HybridArmEnv(EnvBase):
    """Goal reaching with the coupled hybrid rigid-pneumatic arm, batched (``batch_size=[B]``).

    Each episode starts at home (theta = 0, L = L_rest, at rest at its static equilibrium with the
    holding pressures, ``linearize.equilibrium_state``) with a goal p_goal drawn by
    ``goal_sampler`` (default: forward kinematics of uniform collision-free configurations with
    lengths above rest, ``UniformGoalSampler``).  One step is 5 ms of plant time.

    **Action** (``action: [B, 2N]``, q order, per segment ``[a_tau_i, a_P_i]``):

    * ``action_mode="normalized"`` (the MDP's): a in [-1, 1]^{2N} maps to tau_i = a_tau_i tau_max
      and P_cmd_i = (a_P_i + 1)/2 P_max (``hybridrl.actions.action_to_commands``); the inner
      feedback-linearizing pressure loop (``chamber.feedback_linearizing_flow``, lambda_P = 50 1/s,
      flow clipped at mdot_max) turns P_cmd into the valve flow, evaluated at the current state
      once per step.
    * ``action_mode="raw"`` (for the model-based controllers): a = u = [tau_i, mdot_i] in
      [-tau_max, tau_max] x [-mdot_max, mdot_max] (N m, kg/s).  The |a|^2 reward term uses the
      normalized action [tau / tau_max, mdot / mdot_max].

    Out-of-range actions are clamped to the action spec (``strict_actions=True`` raises
    ValueError instead); non-finite actions and wrong shapes raise ValueError.

    **Observation** ``observation: [B, D]`` = [x_slow, p_ee, p_goal] (+ [P / P_max] with
    ``obs_pressure``), x_slow per segment [theta, theta_dot, L, L_dot] (4N), or
    [sin theta, cos theta, theta_dot, L, L_dot] (5N) with ``obs_sincos``.  ``env.obs_layout``
    maps each block's name to its slice.  D = 4N + 6 (+N with sincos, +N with pressure).

    **History** (``history`` H > 1, ``history_stride`` s): the observation is followed by the
    block ``history`` of H - 1 past *frames*, newest first, at lags s, 2s, .., (H - 1)s steps.
    The frame of step k is [x_slow_k (encoded as above), a_k (the clamped action applied at step
    k, normalized; raw actions divided by their limits)], F = 4N + 2N wide (5N + 2N with
    sincos), so the lag-s frame of the first step holds the state the current one came from and
    the action that moved it.  Before an episode's first step the past frames are its start state
    with the home action (the arm at rest, holding).  A policy with a history can infer an
    unmodelled load from how the arm answered its last commands (the estimator teacher's
    integral action, distilled).  The frames travel in the tensordict as ``obs_history`` [B,
    (H - 1) s, F] (every step is kept, the observation takes every s-th).  D grows by (H - 1) F.
    ``history_actions=False`` keeps the states only (F = 4N or 5N): a cloned policy that sees its
    past actions can copy them (the "copycat" shortcut of behavior cloning from histories).

    **Reward** (paper, "Goal-conditioned MDP"), with s = ``max_reach(p)`` and Phi the collision
    potential with its 0.15 rad margin (``kinematics.collision_potential``)::

        r = -|p_ee - p_goal| / s - 0.01 |a|^2 - min(10 Phi(q), 20) + 10 [settled]
            - 100 [collision or divergence]

    **Episode end.** ``terminated`` on settle (|p_ee - p_goal| < ``tol`` = 10 mm for
    ``settle_steps`` = 20 consecutive steps), collision (``collision_report``: adjacent or
    non-adjacent bellows) or divergence (a non-finite state or one beyond
    ``default_state_bounds``); ``truncated`` after ``max_steps`` = 500 steps.  A diverged env's
    state is replaced by its last finite state (the step's input; home if that was not finite),
    so that NaN never enters the batch; the other envs are unaffected.

    **Resets.** ``reset()`` resets every env; a ``"_reset"`` mask [B, 1] resets only those envs
    (home state, fresh goal, counters at 0) and leaves the others as they are.
    ``reset(td, set_state=True)`` starts from ``td["state"]`` (validated: finite and within the
    bounds) and keeps ``td["desired_goal"]``/``td["goal_q"]`` where given (e.g. a hold test at a
    goal's static equilibrium).  Yaw angles are not wrapped in the state.

    **HER.** ``relabel_reward(td)`` recomputes the reward of stored transitions under a new
    ``desired_goal``; ``relabel_observation(obs, goal)`` rewrites the p_goal block of the
    observation.

    =========================  ============  ===================================================
    key (``[B, ...]``)         unit          meaning
    =========================  ============  ===================================================
    ``observation [D]``        rad, rad/s,   [x_slow, p_ee, p_goal] (+ P / P_max), see above
                               m, m/s, m, -
    ``achieved_goal [3]``      m             end-effector position p_ee (for HER relabelling)
    ``desired_goal [3]``       m             goal p_goal (state: travels into the next step)
    ``goal_q [2N]``            rad, m        the configuration the sampler drew p_goal from
    ``state [6N]``             SI            plant state, per segment [theta, theta_dot, L,
                                             L_dot, P (Pa gauge), z (rad)]
    ``u [2N]``                 N m, kg/s     plant input [tau_i, mdot_i] applied in the step
                                             that led here (zeros after reset)
    ``dist [1]``               m             |p_ee - p_goal|
    ``episode_step [1]``       steps         steps taken in this episode (int64)
    ``in_tol_steps [1]``       steps         consecutive steps inside ``tol`` (int64)
    ``settled [1]``            bool          in tolerance for ``settle_steps`` steps
    ``collision [1]``          bool          ``collision_adjacent | collision_non_adjacent``
    ``collision_adjacent``     bool          a pitch joint at its bellows' touching angle
    ``collision_non_adjacent`` bool          capsules of non-adjacent bellows overlap (N >= 3)
    ``diverged [1]``           bool          state non-finite or beyond the bounds
    ``action [2N]``            -, or N m,    normalized [a_tau, a_P] or raw [tau, mdot]
                               kg/s
    ``reward [1]``             -             the reward above
    =========================  ============  ===================================================

    Args:
        params: the *plant's* ``ArmParams`` (a perturbed plant is just another ArmParams), or N
            for ``presets(N)`` (N in 1..5).
        batch_size: number of envs B (int or ``[B]``).
        action_mode: ``"normalized"`` or ``"raw"``.
        device, dtype: where and in which precision the batch runs.
        max_steps: episode length before truncation (paper: 500).
        goal_sampler: object with ``sample(n, generator, dtype, device) -> (p_goal [n, 3],
            q_goal [n, 2N])``; default ``UniformGoalSampler(params)``.
        seed: seed of the env's own ``torch.Generator`` (None: drawn from the global RNG).
        obs_pressure: append P / P_max to the observation (the paper's model-free variant).
        obs_sincos: encode joint angles as (sin theta, cos theta).
        strict_actions: raise on out-of-range actions instead of clamping.
        lambda_P: inner pressure-loop rate (1/s).
        pressure_model: ``"dynamic"`` (eq. 4 with the inner loop) or ``"ideal"``: the rigid-plant
          ablation of RQ6, pressure dynamics removed (P := P_cmd at the start and the end of
          every step, zero valve flow; normalized actions only).
        tol: settle tolerance (m); settle_steps: consecutive steps inside it.
        collision_margin: margin (rad) of the collision potential Phi.
        state_bounds: overrides of ``default_state_bounds`` (dict, same keys).
        history, history_stride: past frames in the observation (see **History**; 1 = none).
        history_actions: the frames carry the action applied (default) or the state alone.
        compile_plant: step the plant with ``plant.integrate.compiled_step`` (torch.compile;
            the first step compiles, tens of seconds; about 2.6x the eager plant at batch 4096).
        payload_step: env step K at which ``params.payload`` attaches (a load picked up during
            the motion); before it the plant is ``params`` without the payload, and episodes
            start at home at rest on that unloaded plant.  0 (default): loaded from the start.
        sensor_noise: S, the scale of the measurement noise model ``SENSOR_NOISE`` applied to
            what the policy sees (the observation's x_slow, p_ee from the measured joints, P and
            ``obs_state``); reward, distance, settling and collisions stay those of the true
            state.  0 (default): exact measurements.
        obs_state: append the measured plant state [theta, theta_dot, L, L_dot, P] per segment
            (5N, SI units; layout key ``x_meas``) to the observation: what an observer in the
            policy's loop needs (``hybridrl.robust``).
    """

    batch_locked = True
    _supports_set_state = True

    def __init__(self, params: ArmParams | int = 3, batch_size=(1,), action_mode: str = "normalized",
                 device="cpu", dtype: torch.dtype = torch.float32, max_steps: int = 500,
                 goal_sampler=None, seed: int | None = None, obs_pressure: bool = False,
                 obs_sincos: bool = False, strict_actions: bool = False, lambda_P: float = 50.0,
                 tol: float = 0.010, settle_steps: int = 20, collision_margin: float = 0.15,
                 state_bounds: dict | None = None, pressure_model: str = "dynamic",
                 history: int = 1, history_stride: int = 1, history_actions: bool = True,
                 compile_plant: bool = False, payload_step: int = 0, sensor_noise: float = 0.0,
                 obs_state: bool = False):
        if isinstance(params, bool) or not isinstance(params, (int, ArmParams)):
            raise TypeError(f"params must be an ArmParams or an int N, got {type(params).__name__}")
        p = presets(params) if isinstance(params, int) else params
        if isinstance(batch_size, int):
            batch_size = (batch_size,)
        batch_size = torch.Size(batch_size)
        if len(batch_size) != 1 or batch_size[0] < 1:
            raise ValueError(f"batch_size={tuple(batch_size)} must be [B] with B >= 1")
        if action_mode not in ACTION_MODES:
            raise ValueError(f"action_mode={action_mode!r}; allowed: {ACTION_MODES}")
        if not isinstance(max_steps, int) or max_steps < 1:
            raise ValueError(f"max_steps={max_steps!r} must be a positive integer")
        if not isinstance(settle_steps, int) or settle_steps < 1:
            raise ValueError(f"settle_steps={settle_steps!r} must be a positive integer")
        for name, v in (("lambda_P", lambda_P), ("tol", tol), ("collision_margin", collision_margin)):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name}={v!r} must be a finite positive number")
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"dtype={dtype}; allowed: torch.float32, torch.float64")
        if pressure_model not in PRESSURE_MODELS:
            raise ValueError(f"pressure_model={pressure_model!r}; allowed: {PRESSURE_MODELS}")
        for name, v in (("history", history), ("history_stride", history_stride)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name}={v!r} must be an integer >= 1")
        if isinstance(payload_step, bool) or not isinstance(payload_step, int) or payload_step < 0:
            raise ValueError(f"payload_step={payload_step!r} must be an integer >= 0 (env steps)")
        if not (isinstance(sensor_noise, (int, float)) and math.isfinite(sensor_noise)
                and sensor_noise >= 0):
            raise ValueError(f"sensor_noise={sensor_noise!r} must be a finite number >= 0")
        if sensor_noise > 0 and history > 1:
            raise ValueError(f"sensor_noise={sensor_noise!r} with history={history}: history "
                             "frames carry the true state; use one or the other")
        if pressure_model == "ideal" and action_mode != "normalized":
            raise ValueError("pressure_model='ideal' commands pressure directly and needs "
                             f"action_mode='normalized' (got {action_mode!r})")
        super().__init__(device=device, batch_size=batch_size)
        self.pressure_model = pressure_model
        self.params = p
        self.compile_plant = bool(compile_plant)
        # the plant step: eager, or compiled on the first step (``plant.integrate.CompiledStep``)
        self._plant_step = compiled_step(p) if self.compile_plant else partial(plant_step, p)
        self.payload_step = int(payload_step) if p.payload > 0 else 0
        self.sensor_noise = float(sensor_noise)
        self.obs_state = bool(obs_state)
        p_start = p  # the plant episodes start on (its home equilibrium)
        if self.payload_step > 0:
            p_start = p.replace(payload=0.0)
            self._plant_step_unloaded = compiled_step(p_start) if self.compile_plant \
                else partial(plant_step, p_start)
        self.action_mode = action_mode
        self.dtype = dtype
        self.max_steps = max_steps
        self.obs_pressure = bool(obs_pressure)
        self.obs_sincos = bool(obs_sincos)
        self.history, self.history_stride = int(history), int(history_stride)
        self.history_actions = bool(history_actions)
        self.strict_actions = bool(strict_actions)
        self.lambda_P = float(lambda_P)
        self.tol = float(tol)
        self.settle_steps = settle_steps
        self.collision_margin = float(collision_margin)
        self.reach = max_reach(p)
        bounds = default_state_bounds(p)
        if state_bounds:
            unknown = set(state_bounds) - set(bounds)
            if unknown:
                raise ValueError(f"unknown state_bounds keys {sorted(unknown)}; "
                                 f"allowed: {sorted(bounds)}")
            bounds.update({k: float(v) for k, v in state_bounds.items()})
        self.state_bounds = bounds
        self.goal_sampler = UniformGoalSampler(p, margin=collision_margin) \
            if goal_sampler is None else goal_sampler
        # home: theta = 0, L = L_rest, at rest with the holding pressures (float64, then cast)
        q_home = torch.zeros(p.nq, dtype=torch.float64)
        q_home[1::2] = p.L_rest
        x_home, u_home = equilibrium_state(p_start, q_home)
        kw = dict(dtype=dtype, device=self.device)
        self.x_home = x_home.to(**kw)
        self.q_home = q_home.to(**kw)
        self.u_home = u_home.to(**kw)  # [tau_0, mdot = 0]
        nN = p.n
        if action_mode == "normalized":
            lo, hi = -torch.ones(p.nq, **kw), torch.ones(p.nq, **kw)
        else:
            hi = torch.tensor([p.tau_max, p.mdot_max] * nN, **kw)
            lo = -hi
        self._a_lo, self._a_hi = lo, hi
        self._a_scale = hi  # raw -> normalized for the |a|^2 term (ones in normalized mode)
        self.state_layout = StateLayout(nN)  # named indices of x [6N]
        self._pin = torch.tensor(self.state_layout.q, device=self.device)
        self._slow = torch.tensor(self.state_layout.slow, device=self.device)
        self.obs_layout = self._layout()
        self._make_specs()
        self.set_seed(seed)

    # ------------------------------------------------------------------------------------------
    # specs (written once)
    # ------------------------------------------------------------------------------------------
    def _layout(self) -> ObsLayout:
        return ObsLayout(self.params.n, sincos=self.obs_sincos, pressure=self.obs_pressure,
                         history_width=(self.history - 1) * self.frame_dim,
                         state=self.obs_state)

    @property
    def frame_dim(self) -> int:
        """Width F of one history frame [x_slow, a] (or [x_slow] without ``history_actions``)."""
        n = self.params.n
        return (5 * n if self.obs_sincos else 4 * n) + (2 * n if self.history_actions else 0)

    @property
    def obs_dim(self) -> int:
        return self.obs_layout.dim

    def _make_specs(self):
        B, p, dt, dev = self.batch_size, self.params, self.dtype, self.device
        one = (*B, 1)
        flag = lambda: Categorical(n=2, shape=one, dtype=torch.bool, device=dev)  # noqa: E731
        cont = lambda *s: Unbounded(shape=(*B, *s), dtype=dt, device=dev)  # noqa: E731
        count = lambda: Unbounded(shape=one, dtype=torch.int64, device=dev)  # noqa: E731
        state = {STATE: cont(p.nx), DESIRED: cont(3), GOAL_Q: cont(p.nq),
                 EPISODE_STEP: count(), IN_TOL: count()}
        if self.history > 1:
            state[HISTORY] = cont((self.history - 1) * self.history_stride, self.frame_dim)
        obs = {OBS: cont(self.obs_dim), ACHIEVED: cont(3), U: cont(p.nq), DIST: cont(1),
               **{k: flag() for k in INFO_FLAGS}}
        self.observation_spec = Composite({**obs, **{k: v.clone() for k, v in state.items()}},
                                          shape=B, device=dev)
        self.state_spec = Composite(state, shape=B, device=dev)
        self.action_spec = Bounded(low=self._a_lo.expand(*B, p.nq).clone(),
                                   high=self._a_hi.expand(*B, p.nq).clone(),
                                   shape=(*B, p.nq), dtype=dt, device=dev)
        self.reward_spec = Unbounded(shape=one, dtype=dt, device=dev)
        self.done_spec = Composite(done=flag(), terminated=flag(), truncated=flag(),
                                   shape=B, device=dev)

    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            seed = int(torch.empty((), dtype=torch.int64).random_().item())
        rng = torch.Generator(device=self.device)
        rng.manual_seed(int(seed))
        self.rng = rng

    # ------------------------------------------------------------------------------------------
    # helpers
    # ------------------------------------------------------------------------------------------
    def home_action(self) -> torch.Tensor:
        """The action [B, 2N] that holds home: holding torques and, in normalized mode, the
        holding pressures as P_cmd (raw mode: holding torques and zero flow)."""
        p = self.params
        tau0 = self.u_home[0::2]
        if self.action_mode == "raw":
            a = self.u_home.clone()
        else:
            P0 = self.x_home[self.state_layout.strided("P")]
            a = torch.stack([tau0 / p.tau_max, 2 * P0 / p.P_max - 1], -1).flatten()
        return a.expand(*self.batch_size, p.nq).clone()

    def _q(self, x: torch.Tensor) -> torch.Tensor:
        return x[..., self._pin]

    def _slow_obs(self, x: torch.Tensor) -> torch.Tensor:
        """x: [B, 6N] -> x_slow [B, 4N] (or [B, 5N] with sincos), as in the observation."""
        xs = x[..., self._slow]
        if self.obs_sincos:
            s = xs.unflatten(-1, (self.params.n, 4))
            th = s[..., 0]
            xs = torch.stack([th.sin(), th.cos(), s[..., 1], s[..., 2], s[..., 3]], -1).flatten(-2)
        return xs

    def _frame(self, x: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """History frame [B, F] of state x [B, 6N] and the clamped action a [B, 2N] applied there."""
        if not self.history_actions:
            return self._slow_obs(x)
        return torch.cat([self._slow_obs(x), (a / self._a_scale).to(x.dtype)], -1)

    def _measure(self, x: torch.Tensor) -> torch.Tensor:
        """The measured state [B, 6N] of the true state x: ``SENSOR_NOISE`` scaled by
        ``sensor_noise`` (module docstring; z is returned as it is but never observed)."""
        S = self.sensor_noise
        if S == 0:
            return x
        c = SENSOR_NOISE
        s = self.state_layout.segments(x)

        def noise(std):
            return S * std * torch.randn(s.shape[:-1], generator=self.rng, dtype=x.dtype,
                                         device=x.device)

        def quantize(v, lsb):
            return torch.round(v / (S * lsb)) * (S * lsb)

        m = torch.stack([quantize(s[..., 0], c["theta_lsb"]), s[..., 1] + noise(c["theta_dot_std"]),
                         quantize(s[..., 2], c["L_lsb"]), s[..., 3] + noise(c["L_dot_std"]),
                         s[..., 4] + noise(c["P_std"]), s[..., 5]], -1)
        return m.flatten(-2)

    def _observe(self, x: torch.Tensor, goal: torch.Tensor, hist: torch.Tensor | None = None):
        """x: [B, 6N], goal: [B, 3], hist: [B, (H-1)s, F] (history > 1) -> (observation [B, D],
        p_ee [B, 3], q [B, 2N]) of the true state; the observation is built from its
        measurement (``_measure``)."""
        p = self.params
        q = self._q(x)
        p_ee = forward_kinematics(p, q)
        xm = self._measure(x)
        p_ee_m = p_ee if xm is x else forward_kinematics(p, self._q(xm))
        parts = [self._slow_obs(xm), p_ee_m, goal]
        if self.obs_pressure:
            parts.append(xm[..., self.state_layout.strided("P")] / p.P_max)
        if self.history > 1:
            s = self.history_stride
            parts.append(hist[:, s - 1::s].flatten(1))
        if self.obs_state:
            # x_meas: [theta, theta_dot, L, L_dot, P] per segment (z is never observed)
            parts.append(self.state_layout.segments(xm)[..., :5].flatten(-2))
        return torch.cat(parts, -1), p_ee, q

    def _in_bounds(self, x: torch.Tensor) -> torch.Tensor:
        """x: [B, 6N] -> [B] bool: finite and within ``state_bounds``."""
        b = self.state_bounds
        s = self.state_layout.segments(x)
        ok = torch.isfinite(x).all(-1)
        ok &= (s[..., 1].abs() <= b["theta_dot"]).all(-1)
        ok &= ((s[..., 2] >= b["L_lo"]) & (s[..., 2] <= b["L_hi"])).all(-1)
        ok &= (s[..., 3].abs() <= b["L_dot"]).all(-1)
        ok &= ((s[..., 4] >= b["P_lo"]) & (s[..., 4] <= b["P_hi"])).all(-1)
        ok &= (s[..., 5].abs() <= b["z"]).all(-1)
        return ok

    def _check_action(self, a: torch.Tensor) -> torch.Tensor:
        want = (*self.batch_size, self.params.nq)
        if tuple(a.shape) != want:
            raise ValueError(f"action has shape {tuple(a.shape)}, expected {want} = [B, 2N]")
        a = a.to(self.dtype)
        finite = torch.isfinite(a).all(-1)
        if not bool(finite.all()):
            bad = (~finite).nonzero().flatten().tolist()
            raise ValueError(f"non-finite action in envs {bad[:10]}"
                             f"{' ...' if len(bad) > 10 else ''}: {a[bad[:3]].tolist()}")
        out = (a < self._a_lo) | (a > self._a_hi)
        if self.strict_actions and bool(out.any()):
            bad = out.any(-1).nonzero().flatten().tolist()
            raise ValueError(f"action out of range in envs {bad[:10]}: {a[bad[:3]].tolist()}; "
                             f"allowed [{self._a_lo.tolist()}, {self._a_hi.tolist()}] "
                             f"({self.action_mode} mode)")
        return torch.minimum(torch.maximum(a, self._a_lo), self._a_hi)

    def _plant_input(self, x: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """Clamped action [B, 2N] -> plant input u = [tau_i, mdot_i] [B, 2N]."""
        if self.action_mode == "raw":
            return a
        p = self.params
        tau, P_cmd = action_to_commands(p, a)
        s = self.state_layout.segments(x)
        mdot = feedback_linearizing_flow(p, s[..., 2], s[..., 3], s[..., 4], P_cmd, self.lambda_P)
        return torch.stack([tau, mdot], -1).flatten(-2)

    def _outcome(self, x, goal, in_tol_prev, hist=None):
        """Kinematic outcome of state x: observation, flags and the counter of steps in tol."""
        obs, p_ee, q = self._observe(x, goal, hist)
        dist = (p_ee - goal).norm(dim=-1, keepdim=True)
        in_tol = torch.where(dist < self.tol, in_tol_prev + 1, torch.zeros_like(in_tol_prev))
        adj, non = collision_report(self.params, q)
        return obs, p_ee, q, dist, in_tol, adj.unsqueeze(-1), non.unsqueeze(-1)

    def _reward(self, dist, a, q, settled, failed):
        """The paper's per-step reward.  dist: [B, 1] (m), a: [B, 2N] clamped action (raw mode:
        normalized by the limits here), q: [B, 2N], settled/failed: [B, 1] bool -> [B, 1]."""
        a_n = a / self._a_scale
        Phi = collision_potential(self.params, q, margin=self.collision_margin).unsqueeze(-1)
        return (-dist / self.reach - 0.01 * (a_n * a_n).sum(-1, keepdim=True)
                - (10.0 * Phi).clamp_max(20.0) + 10.0 * settled.to(dist.dtype)
                - 100.0 * failed.to(dist.dtype))

    def relabel_reward(self, td: TensorDictBase, settled: torch.Tensor | None = None) -> torch.Tensor:
        """Reward of stored transitions under the goal in ``td["desired_goal"]`` (for HER).

        Reads ``desired_goal`` [..., 3] and ``action`` [..., 2N] at the root and
        ``achieved_goal``, ``state``, ``collision``, ``diverged`` under ``next``; returns
        [..., 1].  Every term is recomputed exactly except the +10 settle bonus, which depends
        on the in-tolerance streak under the new goal that one transition does not determine:
        it is added where ``settled`` ([..., 1] bool, default none) says so.
        """
        nxt = td.get("next")
        goal = td.get(DESIRED)
        dist = (nxt.get(ACHIEVED) - goal).norm(dim=-1, keepdim=True)
        a = torch.minimum(torch.maximum(td.get("action").to(dist.dtype), self._a_lo), self._a_hi)
        if settled is None:
            settled = torch.zeros_like(dist, dtype=torch.bool)
        failed = nxt.get("collision") | nxt.get("diverged")
        return self._reward(dist, a, self._q(nxt.get(STATE)), settled, failed)

    def relabel_observation(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """A copy of ``obs`` [..., D] with its p_goal block replaced by ``goal`` [..., 3]."""
        out = obs.clone()
        out[..., self.obs_layout["p_goal"]] = goal.to(out.dtype)
        return out

    # ------------------------------------------------------------------------------------------
    # EnvBase
    # ------------------------------------------------------------------------------------------
    def _step(self, td: TensorDictBase) -> TensorDictBase:
        p = self.params
        a = self._check_action(td.get("action"))
        x = td.get(STATE)
        goal = td.get(DESIRED)
        # a non-finite incoming state (corrupted outside the env) is diverged and restarts at home
        bad_in = ~torch.isfinite(x).all(-1)
        x_safe = torch.where(bad_in.unsqueeze(-1), self.x_home, x)
        P_cmd = None
        if self.pressure_model == "ideal":
            # rigid-plant ablation (paper RQ6): pressure is an input.  P := P_cmd at the start of
            # the step with zero valve flow (as hybridrl.teachers.pressure.IdealLoop), and again
            # at its end, so that the adiabatic volume term within the step does not carry over
            tau, P_cmd = action_to_commands(p, a)
            P_cmd = P_cmd.to(x_safe.dtype)
            x_safe = x_safe.clone()
            x_safe[..., self.state_layout.strided("P")] = P_cmd
            u = torch.stack([tau, torch.zeros_like(tau)], -1).flatten(-2)
        else:
            u = self._plant_input(x_safe, a)
        if self.payload_step > 0:
            # the payload attaches at env step payload_step: envs before it step the unloaded plant
            loaded = (td.get(EPISODE_STEP).squeeze(-1) >= self.payload_step)
            if bool(loaded.all()):
                x_new = self._plant_step(x_safe, u)
            elif not bool(loaded.any()):
                x_new = self._plant_step_unloaded(x_safe, u)
            else:
                x_new = torch.empty_like(x_safe)
                i1, i0 = loaded.nonzero().flatten(), (~loaded).nonzero().flatten()
                x_new[i1] = self._plant_step(x_safe[i1], u[i1])
                x_new[i0] = self._plant_step_unloaded(x_safe[i0], u[i0])
        else:
            x_new = self._plant_step(x_safe, u)
        if P_cmd is not None:
            x_new = x_new.clone()
            x_new[..., self.state_layout.strided("P")] = P_cmd
        diverged = bad_in | ~self._in_bounds(x_new)
        x_new = torch.where(diverged.unsqueeze(-1), x_safe, x_new)
        diverged = diverged.unsqueeze(-1)
        hist = None
        if self.history > 1:  # the frame of this step (the state it started from, its action)
            hist = torch.cat([self._frame(x_safe, a).unsqueeze(1), td.get(HISTORY)[:, :-1]], 1)
        obs, p_ee, q, dist, in_tol, adj, non = self._outcome(x_new, goal, td.get(IN_TOL), hist)
        settled = in_tol >= self.settle_steps
        collision = adj | non
        reward = self._reward(dist, a, q, settled, collision | diverged)
        terminated = settled | collision | diverged
        k = td.get(EPISODE_STEP) + 1
        truncated = (k >= self.max_steps) & ~terminated
        out = TensorDict({
            OBS: obs, ACHIEVED: p_ee, DESIRED: goal, GOAL_Q: td.get(GOAL_Q), STATE: x_new, U: u,
            DIST: dist, EPISODE_STEP: k, IN_TOL: in_tol, "settled": settled,
            "collision": collision, "collision_adjacent": adj, "collision_non_adjacent": non,
            "diverged": diverged, "reward": reward, "terminated": terminated,
            "truncated": truncated, "done": terminated | truncated,
        }, batch_size=self.batch_size, device=self.device)
        if hist is not None:
            out.set(HISTORY, hist)
        return out

    def _reset(self, td: TensorDictBase | None, **kwargs) -> TensorDictBase:
        p, B = self.params, self.batch_size[0]
        kw = dict(dtype=self.dtype, device=self.device)
        mask = td.get("_reset", None) if td is not None else None
        mask = torch.ones(B, dtype=torch.bool, device=self.device) if mask is None \
            else mask.reshape(B).to(torch.bool)
        idx = mask.nonzero().flatten()

        def prior(key, default):  # the input's value where present (kept for envs not reset)
            v = td.get(key, None) if td is not None else None
            return default.clone() if v is None else v.to(default.dtype).clone()

        if kwargs.get("set_state", False):
            if td is None or td.get(STATE, None) is None:
                raise ValueError("reset(set_state=True) needs a tensordict with a 'state' entry")
            x = td.get(STATE).to(**kw).clone()
            if tuple(x.shape) != (B, p.nx):
                raise ValueError(f"state has shape {tuple(x.shape)}, expected {(B, p.nx)}")
            if not bool(self._in_bounds(x).all()):
                bad = (~self._in_bounds(x)).nonzero().flatten().tolist()
                raise ValueError(f"reset state of envs {bad[:10]} is non-finite or beyond "
                                 f"the state bounds {self.state_bounds}")
            sample_goals = td.get(DESIRED, None) is None
        else:
            x = prior(STATE, self.x_home.expand(B, p.nx))
            x[idx] = self.x_home
            sample_goals = True
        goal = prior(DESIRED, torch.zeros(B, 3, **kw))
        goal_q = prior(GOAL_Q, self.q_home.expand(B, p.nq))
        if sample_goals and idx.numel() > 0:
            g, gq = self.goal_sampler.sample(int(idx.numel()), self.rng, **kw)
            goal[idx], goal_q[idx] = g.to(**kw), gq.to(**kw)
        zeros_i = torch.zeros(B, 1, dtype=torch.int64, device=self.device)
        k = prior(EPISODE_STEP, zeros_i)
        k[idx] = 0
        hist = None
        if self.history > 1:
            # envs reset start with a history of their start state held by the home action
            rows = (self.history - 1) * self.history_stride
            start = self._frame(x, self.home_action()).unsqueeze(1).expand(B, rows, -1)
            hist = prior(HISTORY, start)
            hist[idx] = start[idx]
        obs, p_ee, _ = self._observe(x, goal, hist)
        f = torch.zeros(B, 1, dtype=torch.bool, device=self.device)
        out = TensorDict({
            OBS: obs, ACHIEVED: p_ee, DESIRED: goal, GOAL_Q: goal_q, STATE: x,
            U: torch.zeros(B, p.nq, **kw), DIST: (p_ee - goal).norm(dim=-1, keepdim=True),
            EPISODE_STEP: k,
            IN_TOL: torch.zeros_like(zeros_i), **{name: f.clone() for name in INFO_FLAGS},
        }, batch_size=self.batch_size, device=self.device)
        if hist is not None:
            out.set(HISTORY, hist)
        return out
