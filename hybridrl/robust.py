"""Robust students: a student composed with the disturbance observer, as one stateful policy.

A student distilled on the nominal plant sags under a tip load: the teacher's action depends on
(state, goal, d_hat), the student sees (state, goal).  ``RobustPolicy`` puts the teacher's own
observer (``hybridrl.teachers.observer``, on the nominal model) in the student's loop and
corrects the student's commands as the teacher's feedforward is corrected,

    tau = a_tau tau_max - d_hat_theta,     P_cmd = (a_P + 1) / 2 P_max - d_hat_L / A,

(``../shared/studies/dob_student_probe.md``: no retraining).  The observer removes what the
nominal model does not explain (a load, a mass error); what the student itself gets wrong (its
imitation error, a few mm of static offset near the goal) it cannot see.  For that the policy
also carries integral action on the task error, as a reference shift (the paper's future work,
"a teacher with integral action"): within ``gate`` of the goal

    w <- clip(w + dt / T_i (p_goal - p_ee), -w_max, w_max),   the student sees p_goal + w,

and w = 0 outside it, so that a static offset of the closed loop integrates away (T_i = 0:
off) and a shift wound up while the arm swept through the gate cannot hold it outside (held
instead of reset, it parked 3 of 500 nominal N = 2 goals 30 mm away).  It is one function
of the observation and a carry, so that it exports as one graph any ONNX runtime runs:

    (observation [B, D], carry [B, C]) -> (action [B, 2N], carry_next [B, C]),   C = 10N + 4

    carry = [d_hat (2N, q order: N m on joints, N on bellows) | x_prev (6N, the state of the
             previous call) | u_prev (2N, the plant input [tau_i, mdot_i] applied since) |
             valid (1: 0 at reset) | w (3, the goal shift, m)]

zeros at reset.  The observation is the env's with ``obs_state=True``: the student's own
observation first (its first ``student_obs_dim`` entries), the measured [theta, theta_dot, L,
L_dot, P] per segment last (``x_meas``, SI units).  What the sensors do not give is computed
here as the arm's own controller would:

* the Bouc-Wen state z (not measurable) by eq. (3)'s exact update for the measured twist
  increment phi(L_k) - phi(L_{k-1}) from the previous estimate (z = 0 at home, as the env
  starts);
* the valve flow of the inner pressure loop, mdot = ``feedback_linearizing_flow`` of the
  commanded pressure at the measured state (the env's lambda_P), which with the clipped torque
  is the applied input u the next update needs.

On the first call after a reset (valid = 0) the observer only stores the state (its estimate
stays 0), as ``DisturbanceObserver.update(x, None)``.  The observer's model step is the plant's
own (``plant.integrate``, the branch-free form that traces to one graph).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from .actions import action_to_commands, commands_to_action
from .plant.chamber import feedback_linearizing_flow
from .plant.dynamics import _chain_constants
from .plant.integrate import _bouc_wen, _consts, _geometry, _step_core
from .plant.params import ArmParams
from .sysinfo import provenance
from .plant.scalar import _AREA, _BETA, _TAUMAX, _njit, numba
from .plant.scalar import _bouc_wen as _sc_bouc_wen
from .plant.scalar import _clip as _sc_clip
from .plant.scalar import _geometry as _sc_geometry
from .plant.scalar import _rigid_into as _sc_rigid_into
from .plant.scalar import step_kernel as _sc_step_kernel
from .teachers.observer import CHANNELS, observer_update

# the observer's time constants for the student's loop (s), joints / bellows: the probe's sweep
# (../shared/studies/dob_student_probe.md) found the teacher's 10 / 50 ms too fast for it
T_O_STUDENT, T_O_BELLOWS_STUDENT = 0.04, 0.10
# the goal integrator (s, m, m): T_i swept 0.2-1.0 s at N = 2 nominal (docs/results.md
# section 6); the gate is the paper's estimator's (3 cm), the shift bounded to the same
T_I_STUDENT, GATE_STUDENT, W_MAX_STUDENT = 0.5, 0.03, 0.03


def carry_dim(n: int) -> int:
    """C = 10N + 4 (module docstring)."""
    return 10 * n + 4


def carry_layout(n: int) -> dict:
    """Slices of the carry [B, C] by name (module docstring)."""
    return {"d_hat": [0, 2 * n], "x_prev": [2 * n, 8 * n], "u_prev": [8 * n, 10 * n],
            "valid": [10 * n, 10 * n + 1], "w_goal": [10 * n + 1, 10 * n + 4]}


class RobustPolicy(nn.Module):
    """``student`` (observation [B, D_s] -> normalized action [B, 2N]) inside the disturbance
    observer on the nominal model ``p`` (module docstring).

    student_obs_dim: D_s, the student's observation width (its entries come first).
    T_o, T_o_bellows: the observer's time constants (s); lambda_P: the env's pressure-loop gain
    (1/s); channels: ``"all"`` | ``"joints"`` (as ``DisturbanceObserver``).  T_i (s, 0: off),
    gate (m), w_max (m): the goal integrator; p_ee, p_goal: [start, stop) of the measured
    end-effector position and of the goal in the student's observation (default: the env's
    layout, [x_slow (4N) | p_ee | p_goal]).  The observer runs
    in ``dtype`` (float32 default: ONNX Runtime has no float64 Acos, and float32 keeps the
    estimate to ~1e-4 of the float64 one over an episode), the student in float32.
    """

    def __init__(self, student: nn.Module, p: ArmParams, student_obs_dim: int,
                 T_o: float = T_O_STUDENT, T_o_bellows: float = T_O_BELLOWS_STUDENT,
                 lambda_P: float = 50.0, channels: str = "all", jump_limit: float = 20.0,
                 T_i: float = T_I_STUDENT, gate: float = GATE_STUDENT,
                 w_max: float = W_MAX_STUDENT, p_ee=None, p_goal=None,
                 dtype: torch.dtype = torch.float32):
        super().__init__()
        if not (T_o >= p.dt and T_o_bellows >= p.dt):
            raise ValueError(f"T_o={T_o!r} and T_o_bellows={T_o_bellows!r} s must be >= dt = "
                             f"{p.dt} s (the filter's step)")
        if channels not in CHANNELS:
            raise ValueError(f"channels={channels!r}; allowed: {CHANNELS}")
        if not (lambda_P > 0 and jump_limit > 0):
            raise ValueError(f"lambda_P={lambda_P!r} and jump_limit={jump_limit!r} must be > 0")
        if not (T_i == 0 or T_i >= p.dt) or not (gate > 0 and w_max >= 0):
            raise ValueError(f"T_i={T_i!r} s must be 0 (off) or >= dt = {p.dt} s, gate={gate!r} "
                             f"m > 0 and w_max={w_max!r} m >= 0")
        self.p_ee = list(p_ee) if p_ee is not None else [4 * p.n, 4 * p.n + 3]
        self.p_goal = list(p_goal) if p_goal is not None else [4 * p.n + 3, 4 * p.n + 6]
        if not all(0 <= a and a + 3 == b <= student_obs_dim for a, b in (self.p_ee, self.p_goal)):
            raise ValueError(f"p_ee={self.p_ee} and p_goal={self.p_goal} must be 3-wide slices "
                             f"of the student's observation (width {student_obs_dim})")
        self.T_i, self.gate, self.w_max = float(T_i), float(gate), float(w_max)
        self.student = student.eval()
        self.p, self.n = p, p.n
        self.student_obs_dim = int(student_obs_dim)
        self.T_o, self.T_o_bellows, self.channels = float(T_o), float(T_o_bellows), channels
        self.lambda_P, self.jump_limit, self.dtype = float(lambda_P), float(jump_limit), dtype
        n = p.n
        mask = torch.zeros(p.nq, dtype=dtype)
        mask[0::2] = 1.0
        if channels == "all":
            mask[1::2] = 1.0
        self.register_buffer("mask", mask)
        self.register_buffer("gain", torch.tensor([p.dt / T_o, p.dt / T_o_bellows] * n,
                                                  dtype=dtype))
        self.register_buffer("lim", torch.tensor([p.tau_max, p.area * p.P_max] * n, dtype=dtype))
        self._h = p.dt / p.substeps
        self._K = _consts(p, dtype, torch.device("cpu"), self._h)
        self._segs = _chain_constants(p)
        # one eager call fills the plant's cached constants (``_consts_one``, ``_eye3``, ...):
        # filled first inside ``torch.export``'s trace they would hold fake tensors afterwards
        with torch.no_grad():
            self(torch.zeros(1, self.student_obs_dim + 5 * n), torch.zeros(1, carry_dim(n)))

    @property
    def carry_dim(self) -> int:
        return carry_dim(self.n)

    def config(self) -> dict:
        return {"T_o": self.T_o, "T_o_bellows": self.T_o_bellows, "lambda_P": self.lambda_P,
                "channels": self.channels, "jump_limit": self.jump_limit,
                "T_i": self.T_i, "gate": self.gate, "w_max": self.w_max,
                "p_ee": self.p_ee, "p_goal": self.p_goal,
                "observer_dtype": str(self.dtype).replace("torch.", ""),
                "student_obs_dim": self.student_obs_dim, "carry_dim": self.carry_dim,
                "carry_layout": carry_layout(self.n)}

    def _model_step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """The nominal model's step (``plant.integrate.step`` without its Python-side checks
        and thread split, branch-free: one traced graph).  x: [B, 6N], u: [B, 2N]."""
        p = self.p
        return _step_core(p, self._K, self._segs, x, u, self._h, p.substeps, p.rigid_every,
                          branch_free=True)

    def forward(self, obs: torch.Tensor, carry: torch.Tensor):
        """obs [B, D] (float32), carry [B, C] -> (action [B, 2N] float32, carry_next [B, C]
        in the carry's dtype)."""
        p, n, dt = self.p, self.n, self.dtype
        lay = carry_layout(n)
        c = carry.to(dt)
        d = c[:, lay["d_hat"][0]:lay["d_hat"][1]]
        x_prev = c[:, lay["x_prev"][0]:lay["x_prev"][1]]
        u_prev = c[:, lay["u_prev"][0]:lay["u_prev"][1]]
        valid = c[:, lay["valid"][0]:lay["valid"][1]] > 0.5  # [B, 1]
        w = c[:, lay["w_goal"][0]:lay["w_goal"][1]]
        m = obs[:, obs.shape[1] - 5 * n:].to(dt).unflatten(-1, (n, 5))  # measured x_meas
        th, thd, L, Ld, P = m.unbind(-1)  # [B, N] each
        # z: eq. (3) for the measured twist increment (0 at reset)
        sp = x_prev.unflatten(-1, (n, 6))
        K = self._K
        phi_now, _ = _geometry(p, L, K)
        phi_prev, _ = _geometry(p, sp[..., 2], K)
        z = _bouc_wen(p.beta_bw, sp[..., 5], phi_now - phi_prev, K.one)
        z = torch.where(valid, z, torch.zeros_like(z))
        x = torch.stack([th, thd, L, Ld, P, z], -1).flatten(-2)  # [B, 6N]
        d_new = observer_update(p, d, x_prev, u_prev, x, self.mask, self.gain, self.lim,
                                self.jump_limit, p.dt, self._model_step)
        d = torch.where(valid, d_new, d)
        o_s = obs[:, :self.student_obs_dim].to(torch.float32)
        if self.T_i > 0:  # the goal integrator: a reference shift within the gate
            g0, g1 = self.p_goal
            goal = o_s[:, g0:g1]
            e = (goal - o_s[:, self.p_ee[0]:self.p_ee[1]]).to(dt)
            inside = (e * e).sum(-1, keepdim=True) < self.gate ** 2
            w = torch.where(inside, (w + (p.dt / self.T_i) * e).clamp(-self.w_max, self.w_max),
                            torch.zeros_like(w))
            o_s = torch.cat([o_s[:, :g0], goal + w.to(torch.float32), o_s[:, g1:]], -1)
        a_s = self.student(o_s).to(dt)
        tau, P_cmd = action_to_commands(p, a_s)
        a = commands_to_action(p, tau - d[:, 0::2], P_cmd - d[:, 1::2] / p.area, clip=True)
        # the input the plant gets: the clipped torque and the inner loop's valve flow
        tau_c, P_c = action_to_commands(p, a)
        mdot = feedback_linearizing_flow(p, L, Ld, P, P_c, self.lambda_P)
        u = torch.stack([tau_c, mdot], -1).flatten(-2)
        carry_next = torch.cat([d, x, u, torch.ones_like(d[:, :1]), w], -1).to(carry.dtype)
        return a.to(torch.float32), carry_next


def robust_metadata(student_meta: dict, rp: RobustPolicy, source: str,
                    student_sha256: str | None = None) -> dict:
    """The sidecar of a robust export: the student's metadata (N, task, limits, action map),
    its observation extended by ``obs_state`` (the measured state, ``x_meas`` last), the
    signature and the carry, and the observer's configuration under ``"robust"``."""
    n, d_s = rp.n, rp.student_obs_dim
    endpoint = rp.config().get("observer") == "endpoint"
    meta = {k: v for k, v in student_meta.items()
            if k not in ("network", "input", "output", "quantization", "variant", "provenance")}
    meta["obs_options"] = {**student_meta.get("obs_options", {}), "obs_state": True}
    meta["obs_layout"] = {**student_meta.get("obs_layout", {}), "x_meas": [d_s, d_s + 5 * n]}
    meta["obs_dim"] = d_s + 5 * n
    meta.update({"input": ["observation", "carry"], "output": ["action", "carry_next"],
                 "action_mode": "normalized", "carry_dim": rp.carry_dim,
                 "student_network": student_meta.get("network"),
                 "provenance": provenance(),
                 "robust": {**rp.config(), "student": source,
                            **({"student_sha256": student_sha256} if student_sha256 else {}),
                            "student_provenance": student_meta.get("provenance"),
                            "observer": "endpoint" if endpoint else "step",
                            "observer_model": (
                                "hybridrl.robust_graph: eq. (5) over the step between the two "
                                "measured ends, closed-form M and C q' + G" if endpoint else
                                "hybridrl.teachers.observer.observer_update on the nominal "
                                "model (plant.integrate, branch-free)"),
                            "correction": "tau - d_hat_theta, P_cmd - d_hat_L / A"}})
    return meta


def export_robust(student_path, path_stem, T_o: float = T_O_STUDENT,
                  T_o_bellows: float = T_O_BELLOWS_STUDENT, channels: str = "all",
                  lambda_P: float | None = None, T_i: float = T_I_STUDENT,
                  gate: float = GATE_STUDENT, w_max: float = W_MAX_STUDENT,
                  onnx: bool = True, observer: str = "endpoint", safety: bool = True,
                  safety_margin: float = 0.08, brake_accel: float = 20.0,
                  safety_gain: float = 20.0) -> dict:
    """Compose the exported student ``student_path`` (an ``.onnx`` of ``hybridrl.policy``) with
    the observer and write ``<stem>.pt2``, ``<stem>.onnx`` (signature of the module docstring,
    batch dynamic, opset 18) and ``<stem>.json``.  lambda_P: the env's pressure-loop gain
    (default: the env's).  T_i, gate, w_max: the goal integrator (``RobustPolicy``).
    observer: ``"endpoint"`` (default) composes ``hybridrl.robust_graph.CompactRobustPolicy``
    (the endpoint observer with closed-form rigid terms, ~45 ONNX nodes; ``safety`` and its
    settings: the braking barrier on the pitch torques), ``"step"`` this module's
    ``RobustPolicy`` (the teacher's observer on the plant's 20-substep step, ~7,500 nodes, whose
    ONNX conversion takes minutes).  onnx=False writes the .pt2 and .json only.  Returns
    {"pt2", "onnx", "json"} paths."""
    from pathlib import Path

    import inspect
    import json

    from .envs.goal_env import HybridArmEnv
    from .plant import presets
    from .files import atomic_write
    from .policy import _MAX_BATCH, _quiet_export, _write_onnx_metadata, actor_from_onnx

    if lambda_P is None:  # the env's own default: one source
        lambda_P = inspect.signature(HybridArmEnv.__init__).parameters["lambda_P"].default
    if observer not in ("endpoint", "step"):
        raise ValueError(f"observer={observer!r}; allowed: 'endpoint', 'step'")
    actor, smeta = actor_from_onnx(student_path)
    p = presets(int(smeta["N"]))
    lay = smeta.get("obs_layout", {})
    if observer == "endpoint":
        from .robust_graph import CompactRobustPolicy

        rp = CompactRobustPolicy(actor, p, actor.obs_dim, T_o=T_o, T_o_bellows=T_o_bellows,
                                 channels=channels, T_i=T_i, gate=gate, w_max=w_max,
                                 p_ee=lay.get("p_ee"), p_goal=lay.get("p_goal"), safety=safety,
                                 safety_margin=safety_margin, brake_accel=brake_accel,
                                 safety_gain=safety_gain).eval()
    else:
        rp = RobustPolicy(actor, p, actor.obs_dim, T_o=T_o, T_o_bellows=T_o_bellows,
                          lambda_P=float(lambda_P), channels=channels, T_i=T_i, gate=gate,
                          w_max=w_max, p_ee=lay.get("p_ee"), p_goal=lay.get("p_goal")).eval()
    import hashlib

    meta = robust_metadata(smeta, rp, Path(student_path).name,
                           hashlib.sha256(Path(student_path).read_bytes()).hexdigest())
    meta_s = json.dumps(meta, sort_keys=True, default=str)
    stem = Path(path_stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    pt2, ox, js = (stem.with_suffix(s) for s in (".pt2", ".onnx", ".json"))
    D, C = meta["obs_dim"], rp.carry_dim
    B = torch.export.Dim("B", min=1, max=_MAX_BATCH)
    with torch.no_grad(), _quiet_export():
        ep = torch.export.export(rp, (torch.zeros(2, D), torch.zeros(2, C)),
                                 dynamic_shapes=({0: B}, {0: B}))
    atomic_write(pt2, lambda f: torch.export.save(ep, str(f), extra_files={"metadata.json": meta_s}))
    out = {"pt2": str(pt2), "json": str(js)}
    if onnx:
        def write_onnx(f):
            with torch.no_grad(), _quiet_export():
                torch.onnx.export(ep, f=str(f), dynamo=True, input_names=["observation", "carry"],
                                  output_names=["action", "carry_next"], opset_version=18,
                                  external_data=False, verbose=False)
            _write_onnx_metadata(f, meta_s)

        atomic_write(ox, write_onnx)
        out["onnx"] = str(ox)
    atomic_write(js, lambda f: f.write_text(json.dumps(meta, indent=2, sort_keys=True,
                                                       default=str)))
    return out


# ---------------------------------------------------------------------------------------------
# the fast runtime: the same composition for one arm, observer in compiled scalar code
# ---------------------------------------------------------------------------------------------
# ONNX Runtime runs the exported graph node by node; the observer's model step unrolls 20
# substeps into ~7,400 nodes, about 11 ms per call at batch 1 (docs/results.md section 6), which
# is fine for a batch of arms (12 ms for 500) but not for one arm's 5 ms control period.  For
# one arm the observer's arithmetic is a few microseconds of scalar code: the same equations in
# float64 through the plant's own compiled step (``plant.scalar``), and the student's network
# in compiled float32 code with its weights read from the export (``FastRobustPolicy``).
# the student's forward: float32 dot products that numba may vectorize (fastmath reassociates
# the sums: the actions differ from ONNX Runtime's by float32 rounding, checked in the tests)
numba_fastmath = (numba.njit(cache=True, fastmath=True) if numba is not None
                  else (lambda f: f))
numba_float32 = numba.float32 if numba is not None else float
_F64 = np.dtype(np.float64)


@_njit
def _fast_goal(obs, carry, n, d_s, ee, goal, k_i, gate, w_max, o_s, w):
    """The goal integrator: obs [D], carry [10N + 4] -> o_s [1, D_s] (float32, the student's
    input with the shifted goal), w [3] (next)."""
    e2 = 0.0
    for k in range(3):
        w[k] = carry[10 * n + 1 + k]
        e = obs[goal + k] - obs[ee + k]
        e2 += e * e
    for j in range(d_s):
        o_s[0, j] = obs[j]
    for k in range(3):
        if k_i > 0.0 and e2 < gate * gate:
            w[k] = min(max(w[k] + k_i * (obs[goal + k] - obs[ee + k]), -w_max), w_max)
        elif k_i > 0.0:
            w[k] = 0.0  # outside the gate: reset
        o_s[0, goal + k] = obs[goal + k] + w[k]


@_njit
def _fast_model(carry, n, C, d_th, pitch, link, mass, com, inertia, mask, work, xp):
    """The observer's prediction of this call's state from the previous call's: the nominal
    model step from x_prev under u_prev with the estimate applied as DisturbanceObserver's
    (tau_aug = tau + d_theta, the bellows' d_L as a pressure offset).  carry [10N + 4] ->
    xp [6N]; work [10N] (x0 6N | u0 2N | tau_aug N | -)."""
    d = carry[:2 * n]
    x0 = work[:6 * n]
    u0 = work[6 * n:8 * n]
    tau_aug = work[8 * n:9 * n]
    for k in range(6 * n):
        x0[k] = carry[2 * n + k]
    for k in range(2 * n):
        u0[k] = carry[8 * n + k]
    tmax = C[_TAUMAX]
    for i in range(n):
        x0[6 * i + 4] += d[2 * i + 1] * mask[2 * i + 1] / C[_AREA]
        tau_aug[i] = u0[2 * i] + d[2 * i] * mask[2 * i]
        u0[2 * i] = _sc_clip(tau_aug[i], -tmax, tmax)
    out = _sc_step_kernel(x0, u0, C, d_th, pitch, link, mass, com, inertia)
    for k in range(6 * n):
        xp[k] = out[k]


def _rig_size(n: int) -> int:
    """Entries of ``_fast_observe``'s buffer for the rigid-body terms (``_rig_views``)."""
    return 9 + 47 * n + 28 * n * n


@_njit
def _rig_views(rig, n):
    """rig [9 + 47N + 28N^2] -> the arrays of ``plant.scalar._rigid_into`` (R, seg, body, Iw,
    J, M, b), views of it: one buffer, no allocation per call."""
    nb = 2 * n
    R = rig[0:9].reshape(3, 3)
    o = 9
    seg = rig[o:o + 9 * n].reshape(3, n, 3)
    o += 9 * n
    body = rig[o:o + 9 * nb].reshape(3, nb, 3)
    o += 9 * nb
    Iw = rig[o:o + 9 * nb].reshape(nb, 3, 3)
    o += 9 * nb
    J = rig[o:o + 6 * nb * nb].reshape(2, nb, nb, 3)
    o += 6 * nb * nb
    M = rig[o:o + nb * nb].reshape(nb, nb)
    o += nb * nb
    return R, seg, body, Iw, J, M, rig[o:o + nb]


@_njit
def _fast_observe(m, carry, xp, n, C, pitch, link, mass, com, inertia, mask, gain, lim, jump,
                  dt, x, d, work, rig):
    """m: measured [5N], carry [10N + 4], xp [6N] (``_fast_model`` of carry) -> x [6N] (z
    estimated), d [2N] (updated).  work [15N], rig [``_rig_size(N)``]."""
    valid = carry[10 * n] > 0.5
    for i in range(n):
        Lm = m[5 * i + 2]
        z = 0.0
        if valid:
            phi_now = _sc_geometry(Lm, C)[0]
            phi_prev = _sc_geometry(carry[2 * n + 6 * i + 2], C)[0]
            z = _sc_bouc_wen(C[_BETA], carry[2 * n + 6 * i + 5], phi_now - phi_prev)
        for j in range(5):
            x[6 * i + j] = m[5 * i + j]
        x[6 * i + 5] = z
    for k in range(2 * n):
        d[k] = carry[k]
    if not valid:
        return
    u0 = work[6 * n:8 * n]
    tau_aug = work[8 * n:9 * n]
    tmax = C[_TAUMAX]
    for i in range(n):  # as _fast_model
        tau_aug[i] = carry[8 * n + 2 * i] + d[2 * i] * mask[2 * i]
        u0[2 * i] = _sc_clip(tau_aug[i], -tmax, tmax)
    th, L, thd, Ld = (work[9 * n:10 * n], work[10 * n:11 * n], work[11 * n:12 * n],
                      work[12 * n:13 * n])
    for i in range(n):
        th[i], thd[i], L[i], Ld[i] = x[6 * i], x[6 * i + 1], x[6 * i + 2], x[6 * i + 3]
    R, seg, body, Iw, J, M, b_ = _rig_views(rig, n)
    _sc_rigid_into(th, L, thd, Ld, C, pitch, link, mass, com, inertia, R, seg, body, Iw, J, M,
                   b_)  # M [2N, 2N] in the split order
    ok = True
    r = work[13 * n:15 * n]
    for a in range(2 * n):
        sa = a // 2 + (n if a % 2 else 0)
        acc = 0.0
        for b in range(2 * n):
            sb = b // 2 + (n if b % 2 else 0)
            dq = x[6 * (b // 2) + 1 + 2 * (b % 2)] - xp[6 * (b // 2) + 1 + 2 * (b % 2)]
            acc += M[sa, sb] * dq
        r[a] = acc / dt
        if a % 2 == 0:
            r[a] += tau_aug[a // 2] - u0[a]
        if not (math.isfinite(r[a]) and abs(r[a]) <= jump * lim[a]):
            ok = False
    if ok:
        for a in range(2 * n):
            v = d[a] + gain[a] * (r[a] * mask[a])
            d[a] = min(max(v, -lim[a]), lim[a])


@_njit
def _fast_pre(m, carry, n, C, d_th, pitch, link, mass, com, inertia, mask, gain, lim, jump, dt,
              x, d, work):
    """m: measured [5N], carry [10N + 4] -> x [6N] (z estimated), d [2N] (updated): the
    observer's update (``_fast_model`` then ``_fast_observe``).  work [21N]."""
    xp = work[15 * n:21 * n]
    if carry[10 * n] > 0.5:
        _fast_model(carry, n, C, d_th, pitch, link, mass, com, inertia, mask, work, xp)
    _fast_observe(m, carry, xp, n, C, pitch, link, mass, com, inertia, mask, gain, lim, jump,
                  dt, x, d, work, np.empty(9 + 47 * n + 28 * n * n))


@_njit
def _fast_post(a_s, d, x, w, n, tau_max, P_max, area, V_dead, kappa, P_atm, RgT, mdot_max, lam,
               a, carry):
    """a_s: the student's action [2N] -> a [2N] (corrected), carry [10N + 4] (next)."""
    for i in range(n):
        t = a_s[2 * i] * tau_max - d[2 * i]
        pc = (a_s[2 * i + 1] + 1.0) * 0.5 * P_max - d[2 * i + 1] / area
        a0 = min(max(t / tau_max, -1.0), 1.0)
        a1 = min(max(2.0 * pc / P_max - 1.0, -1.0), 1.0)
        a[2 * i], a[2 * i + 1] = a0, a1
        P_c = (a1 + 1.0) * 0.5 * P_max
        L, Ld, P = x[6 * i + 2], x[6 * i + 3], x[6 * i + 4]
        V = V_dead + area * L
        mdot = (V * lam * (P_c - P) + kappa * (P + P_atm) * area * Ld) / (kappa * RgT)
        carry[8 * n + 2 * i] = a0 * tau_max
        carry[8 * n + 2 * i + 1] = min(max(mdot, -mdot_max), mdot_max)
    for k in range(2 * n):
        carry[k] = d[k]
    for k in range(6 * n):
        carry[2 * n + k] = x[k]
    carry[10 * n] = 1.0
    for k in range(3):
        carry[10 * n + 1 + k] = w[k]


def _mlp_arrays(actor) -> tuple:
    """(sincos, th_idx, rest_idx, Ws, bs, relu) of a StudentActor for ``_fast_pack``: the
    layers W_l [out, in] float32, the input normalization folded into the first as
    ``policy._FoldedDeterministic`` folds it (W_0 / std, b_0 - (W_0 / std) mean, in float64),
    the head cut to the action mean."""
    import numpy as np

    if actor.goal_error or actor.activation not in ("relu", "tanh"):
        raise ValueError(f"FastRobustPolicy's forward runs encode none / sincos students "
                         f"without goal_error, relu or tanh; got goal_error={actor.goal_error}, "
                         f"activation={actor.activation!r}")
    lin = [m for m in actor.trunk if isinstance(m, nn.Linear)] + [actor.head]
    Ws = [m.weight.detach().double().numpy() for m in lin]
    bs = [m.bias.detach().double().numpy() for m in lin]
    mean, std = actor.obs_mean.double().numpy(), actor.obs_std.double().numpy()
    Ws[0], bs[0] = Ws[0] / std, bs[0] - (Ws[0] / std) @ mean
    Ws[-1], bs[-1] = Ws[-1][:actor.act_dim], bs[-1][:actor.act_dim]
    return (actor.encode == "sincos", actor.theta_idx.numpy().astype(np.int64),
            actor.rest_idx.numpy().astype(np.int64),
            tuple(np.ascontiguousarray(W, np.float32) for W in Ws),
            tuple(np.ascontiguousarray(b, np.float32) for b in bs), actor.activation == "relu")


def student_from_robust_onnx(path):
    """The ``StudentActor`` inside a robust ONNX export -> (actor, metadata): a step-observer
    file's from its ``student.*`` initializers and the metadata's ``student_network``; an
    endpoint file (whose graph holds the student folded into the observer's layers) from the
    student export it was composed from, named in its metadata and looked up beside it, checked
    against the recorded sha256."""
    import hashlib
    import json
    from pathlib import Path

    import onnx
    from onnx import numpy_helper

    from .policy import StudentActor, actor_from_onnx

    model = onnx.load(str(path))
    meta = json.loads({e.key: e.value for e in model.metadata_props}["metadata.json"])
    rb = meta.get("robust", {})
    if rb.get("observer", "step") == "endpoint":
        src = Path(path).parent / rb["student"]
        if not src.exists():
            raise ValueError(f"{path}: its student {rb['student']} is not beside it; allowed: the "
                             "robust file next to the student export it was composed from")
        sha = hashlib.sha256(src.read_bytes()).hexdigest()
        if rb.get("student_sha256") not in (None, sha):
            raise ValueError(f"{path}: {src} is not the student it was composed from (sha256 "
                             f"{sha[:12]}, recorded {rb['student_sha256'][:12]})")
        return actor_from_onnx(src)[0], meta
    actor = StudentActor.from_config(meta["student_network"])
    sd = {i.name[len("student."):]: torch.from_numpy(numpy_helper.to_array(i).copy())
          for i in model.graph.initializer if i.name.startswith("student.")}
    missing, unexpected = actor.load_state_dict(sd, strict=False)
    if set(missing) - {"theta_idx", "rest_idx"} or unexpected:
        raise ValueError(f"{path}: student initializers do not match student_network: missing "
                         f"{sorted(set(missing) - {'theta_idx', 'rest_idx'})}, unexpected "
                         f"{sorted(unexpected)}")
    return actor.eval(), meta


# --- one decision in one compiled call -------------------------------------------------------
# A numba call costs ~0.1-0.3 us per argument to unbox (a tuple of arrays ~3 us here), and the
# four calls above took ~10 us of a ~45 us decision in dispatch alone.  So ``FastRobustPolicy``
# packs every constant into three flat arrays once (``_fast_pack``: float64, int64 and the
# network's float32 weights) and runs observer, goal integrator, network and correction in
# one call (``_fast_decide``), with its work buffers preallocated.

# header of the int64 parameter vector (offsets into the float64 / float32 vectors)
(_I_N, _I_DS, _I_EE, _I_GOAL, _I_D, _I_SINCOS, _I_RELU, _I_NL, _I_WIDTH, _I_TH, _I_NTH,
 _I_REST, _I_NREST, _I_LAYERS, _I_PITCH, _I_W64, _I_W32, _I_HEAD) = range(18)
# scalars at the head of the float64 parameter vector
(_F_JUMP, _F_DT, _F_KI, _F_GATE, _F_WMAX, _F_TAUMAX, _F_PMAX, _F_AREA, _F_VDEAD, _F_KAPPA,
 _F_PATM, _F_RGT, _F_MDOTMAX, _F_LAM, _F_HEAD) = range(15)


def _pack_layers(Ws, bs) -> tuple:
    """(layer table [5 per layer], weights float32, widest layer) of ``_fast_mlp_flat``: each
    layer's W^T [in, out] row-major and its bias when in <= ``AXPY_MAX_IN``, else W [out, in],
    the bias, then W^T again; the table gives (out, in, offset of the first matrix, of the bias,
    of W^T or -1)."""
    import numpy as np

    wf, layers = [], []
    off = 0
    for W, b in zip(Ws, bs):
        wide = W.shape[1] > AXPY_MAX_IN  # wide: W for dot products and W^T for sparse inputs
        layers += [W.shape[0], W.shape[1], off, off + W.size, off + W.size + b.size if wide
                   else -1]
        wf += [np.ascontiguousarray(W if wide else W.T).ravel(), b]
        off += W.size + b.size
        if wide:
            wf.append(np.ascontiguousarray(W.T).ravel())
            off += W.size
    return layers, np.concatenate(wf).astype(np.float32), max(max(W.shape) for W in Ws)


def _fast_pack(p: ArmParams, rb: dict, mlp: tuple, obs_dim: int) -> tuple:
    """(f64 float64, ipar int64, f32 float32) of ``_fast_decide`` for arm ``p``, the robust
    record ``rb`` of a robust export's metadata, ``_mlp_arrays`` of its student and the
    observation's width.  f64: the constants (``_fast_views``), then the work vector w64
    (from ipar[_I_W64]); f32: the network's weights, then the float32 work vector w32 (from
    ipar[_I_W32]).  The weights hold each layer: W^T [in, out] row-major and its bias [out] when
    in <= ``AXPY_MAX_IN``, else W [out, in], the bias, then W^T again; ipar's layer table gives
    (out, in, offset of the first matrix, of the bias, of W^T or -1) per layer."""
    import numpy as np

    from .plant.scalar import _pack

    n = p.n
    C, d_th, pitch, link, mass, com, inertia = _pack(p)
    mask = np.zeros(2 * n)
    mask[0::2] = 1.0
    if rb["channels"] == "all":
        mask[1::2] = 1.0
    gain = np.array([p.dt / rb["T_o"], p.dt / rb["T_o_bellows"]] * n)
    lim = np.array([p.tau_max, p.area * p.P_max] * n)
    head = np.zeros(_F_HEAD)
    head[[_F_JUMP, _F_DT, _F_KI, _F_GATE, _F_WMAX]] = (
        float(rb["jump_limit"]), p.dt, p.dt / rb["T_i"] if rb["T_i"] > 0 else 0.0,
        float(rb["gate"]), float(rb["w_max"]))
    head[[_F_TAUMAX, _F_PMAX, _F_AREA, _F_VDEAD, _F_KAPPA, _F_PATM, _F_RGT, _F_MDOTMAX,
          _F_LAM]] = (p.tau_max, p.P_max, p.area, p.V_dead, p.kappa, p.P_atm, p.RgT,
                      p.mdot_max, float(rb["lambda_P"]))
    fpar = np.concatenate([head, C, d_th, link, mass, com.ravel(), inertia.ravel(), mask, gain,
                           lim])
    sincos, th_idx, rest_idx, Ws, bs, relu = mlp
    layers, wf, width = _pack_layers(Ws, bs)
    ip = np.zeros(_I_HEAD, np.int64)
    ip[[_I_N, _I_DS, _I_EE, _I_GOAL, _I_D]] = (n, int(rb["student_obs_dim"]), int(rb["p_ee"][0]),
                                               int(rb["p_goal"][0]), int(obs_dim))
    ip[[_I_SINCOS, _I_RELU, _I_NL, _I_WIDTH]] = int(sincos), int(relu), len(Ws), width
    tail = [th_idx, rest_idx, np.array(layers, np.int64), pitch]
    o = _I_HEAD
    for k, arr in zip((_I_TH, _I_REST, _I_LAYERS, _I_PITCH), tail):
        ip[k] = o
        o += arr.size
    ip[_I_NTH], ip[_I_NREST] = th_idx.size, rest_idx.size
    # the work vectors ride at the ends of the constant ones (fewer arguments to unbox per
    # call): f64 = [fpar | w64], f32 = [weights | w32]
    ip[_I_W64], ip[_I_W32] = fpar.size, wf.size
    ipar = np.concatenate([ip] + [np.asarray(a, np.int64) for a in tail])
    f64 = np.concatenate([fpar, np.zeros(_w64_size(n))])
    f32 = np.concatenate([wf, np.zeros(int(rb["student_obs_dim"]) + 2 * width, np.float32)])
    return f64, ipar, f32


# a layer whose input is at most this wide runs as accumulations of W^T's rows (the input
# layer: each of its few rows is a long unit-stride axpy); wider ones as dot products four rows
# at a time (one read of x per four rows; measured on the 2 GHz AMD EPYC: 512 x 14 1.4 us as
# rows of W^T against 2.6 us as dot products, 128 x 512 5.0 us against 11.0 us), unless fewer
# than SPARSE_MAX of their inputs are nonzero: then as rows of W^T again, the zero rows skipped
# (the N = 3 student's third layer sees 72 % ReLU zeros: 512 x 512 in ~16 us against ~23 us)
AXPY_MAX_IN = 64
SPARSE_MAX = 0.4


@numba_fastmath
def _fast_mlp_flat(o_s, ipar, wf, h0, h1, out):
    """The student's deterministic action tanh(mu) on ``_fast_pack``'s flat weights: o_s [D_s]
    float32 -> out [2N] float64 ((sin, cos) of the angles first for a sincos student, ReLU or
    tanh between the layers; h0, h1: work vectors as wide as the widest layer).  Inner loops index views by the range's own index (an offset index
    would carry numba's negative-index wraparound test into the loop, which then does not
    vectorize)."""
    x = h0
    if ipar[_I_SINCOS] == 1:
        k, t0, r0 = ipar[_I_NTH], ipar[_I_TH], ipar[_I_REST]
        for i in range(k):
            x[i] = math.sin(o_s[ipar[t0 + i]])
            x[k + i] = math.cos(o_s[ipar[t0 + i]])
        for i in range(ipar[_I_NREST]):
            x[2 * k + i] = o_s[ipar[r0 + i]]
    else:
        for i in range(o_s.shape[0]):
            x[i] = o_s[i]
    y = h1
    nl = ipar[_I_NL]
    relu = ipar[_I_RELU] == 1
    zero = numba_float32(0.0)
    for li in range(nl):
        lo = ipar[_I_LAYERS] + 5 * li
        n_out, n_in, w0, b0, t0 = (ipar[lo], ipar[lo + 1], ipar[lo + 2], ipar[lo + 3],
                                   ipar[lo + 4])
        bias = wf[b0:b0 + n_out]
        rows_of_wt = t0 < 0  # a narrow layer is stored as W^T only
        if t0 >= 0:  # a wide one as W, and as W^T (at t0) for inputs mostly ReLU zeros
            nz = 0
            for k in range(n_in):
                if x[k] != zero:
                    nz += 1
            if nz < SPARSE_MAX * n_in:
                rows_of_wt, w0 = True, t0
        if rows_of_wt:  # y = b + sum_k W^T[k] x_k, W^T [in, out], the zero inputs skipped
            for j in range(n_out):
                y[j] = bias[j]
            for k in range(n_in):
                xk = x[k]
                if xk != zero:
                    row = wf[w0 + k * n_out:w0 + (k + 1) * n_out]
                    for j in range(n_out):
                        y[j] += row[j] * xk
        else:  # y_j = b_j + W[j] . x, rows j .. j + 3 together (stored as W [out, in])
            xv = x[0:n_in]
            j = 0
            while j < n_out:
                r0 = wf[w0 + j * n_in:w0 + (j + 1) * n_in]
                if j + 4 <= n_out:
                    r1 = wf[w0 + (j + 1) * n_in:w0 + (j + 2) * n_in]
                    r2 = wf[w0 + (j + 2) * n_in:w0 + (j + 3) * n_in]
                    r3 = wf[w0 + (j + 3) * n_in:w0 + (j + 4) * n_in]
                    a0, a1, a2, a3 = zero, zero, zero, zero
                    for k in range(n_in):
                        xk = xv[k]
                        a0 += r0[k] * xk
                        a1 += r1[k] * xk
                        a2 += r2[k] * xk
                        a3 += r3[k] * xk
                    y[j], y[j + 1] = a0 + bias[j], a1 + bias[j + 1]
                    y[j + 2], y[j + 3] = a2 + bias[j + 2], a3 + bias[j + 3]
                    j += 4
                else:
                    a0 = zero
                    for k in range(n_in):
                        a0 += r0[k] * xv[k]
                    y[j] = a0 + bias[j]
                    j += 1
        if li < nl - 1:
            for j in range(n_out):
                y[j] = max(y[j], zero) if relu else math.tanh(y[j])
        x, y = y, x
    for j in range(out.shape[0]):
        out[j] = math.tanh(x[j])


def _w64_size(n: int) -> int:
    """Entries of ``_fast_decide``'s float64 work vector (layout in ``_fast_views``)."""
    return 50 * n + 4 + _rig_size(n)


@_njit
def _fast_views(fpar, ipar, w64):
    """Views of ``_fast_pack``'s vectors and of the work vector w64 [50N + 4 + rig] = [x 6N |
    d 2N | a_s 2N | w 3 | work 21N | a 2N | prediction: tag 1 | key 10N | xp 6N | rig
    (``_rig_size``)]."""
    n = ipar[_I_N]
    nb = 2 * n
    o = _F_HEAD
    C = fpar[o:o + 25]
    o += 25
    d_th, link, mass = fpar[o:o + n], fpar[o + n:o + 2 * n], fpar[o + 2 * n:o + 2 * n + nb]
    o += 2 * n + nb
    com = fpar[o:o + 3 * nb].reshape(nb, 3)
    o += 3 * nb
    inertia = fpar[o:o + 9 * nb].reshape(nb, 3, 3)
    o += 9 * nb
    mask, gain, lim = fpar[o:o + nb], fpar[o + nb:o + 2 * nb], fpar[o + 2 * nb:o + 3 * nb]
    pitch = ipar[ipar[_I_PITCH]:ipar[_I_PITCH] + n]
    o = 10 * n + 3
    work, a = w64[o:o + 21 * n], w64[o + 21 * n:o + 23 * n]
    o += 23 * n
    key, xp = w64[o + 1:o + 1 + 10 * n], w64[o + 1 + 10 * n:o + 1 + 16 * n]
    rig = w64[o + 1 + 16 * n:]
    return C, d_th, pitch, link, mass, com, inertia, mask, gain, lim, work, a, o, key, xp, rig


@_njit
def _fast_decide(obs, carry, fpar, ipar, wf, a_out, c_out):
    """One decision of the robust policy: obs [D] float64, carry [10N + 4] float64 ->
    a_out [2N] float32 (the corrected action), c_out [10N + 4] float64 (the next carry).
    fpar, ipar, wf: ``_fast_pack``'s f64, ipar, f32 (constants with the work vectors w64
    [``_w64_size``] and w32 [D_s + 2 width] at their ends).
    The observer's model step for this carry is taken from w64's prediction when
    ``_fast_prepare`` made it for the same carry (its key: the carry's first 10N entries, equal
    bit for bit), else computed here: the result is the same either way.  Returns 0, or 1
    (nothing done) when an array is not as wide as it should be."""
    n, d_s = ipar[_I_N], ipar[_I_DS]
    w64, w32 = fpar[ipar[_I_W64]:], wf[ipar[_I_W32]:]
    if (obs.shape[0] != ipar[_I_D] or carry.shape[0] != 10 * n + 4 or a_out.shape[0] != 2 * n
            or c_out.shape[0] != 10 * n + 4):
        return 1
    (C, d_th, pitch, link, mass, com, inertia, mask, gain, lim, work, a, tag, key, xp,
     rig) = _fast_views(fpar, ipar, w64)
    x, d, a_s, w = w64[0:6 * n], w64[6 * n:8 * n], w64[8 * n:10 * n], w64[10 * n:10 * n + 3]
    width = ipar[_I_WIDTH]
    o_s2 = w32[0:d_s].reshape(1, d_s)
    h0, h1 = w32[d_s:d_s + width], w32[d_s + width:d_s + 2 * width]
    m = obs[obs.shape[0] - 5 * n:]
    if carry[10 * n] > 0.5:
        hit = w64[tag] == 1.0
        for k in range(10 * n):
            if key[k] != carry[k]:
                hit = False
        if not hit:
            _fast_model(carry, n, C, d_th, pitch, link, mass, com, inertia, mask, work, xp)
    w64[tag] = 0.0
    _fast_observe(m, carry, xp, n, C, pitch, link, mass, com, inertia, mask, gain, lim,
                  fpar[_F_JUMP], fpar[_F_DT], x, d, work, rig)
    _fast_goal(obs, carry, n, d_s, ipar[_I_EE], ipar[_I_GOAL], fpar[_F_KI], fpar[_F_GATE],
               fpar[_F_WMAX], o_s2, w)
    _fast_mlp_flat(w32[0:d_s], ipar, wf, h0, h1, a_s)
    _fast_post(a_s, d, x, w, n, fpar[_F_TAUMAX], fpar[_F_PMAX], fpar[_F_AREA], fpar[_F_VDEAD],
               fpar[_F_KAPPA], fpar[_F_PATM], fpar[_F_RGT], fpar[_F_MDOTMAX], fpar[_F_LAM],
               a, c_out)
    for k in range(2 * n):
        a_out[k] = a[k]
    return 0


@_njit
def _fast_prepare(carry, fpar, ipar):
    """The observer's model step for the next decision, whose carry will be ``carry`` [10N + 4]
    (the last decision's carry_next), into w64's prediction (``_fast_decide``)."""
    n = ipar[_I_N]
    w64 = fpar[ipar[_I_W64]:]
    (C, d_th, pitch, link, mass, com, inertia, mask, gain, lim, work, a, tag, key, xp,
     rig) = _fast_views(fpar, ipar, w64)
    w64[tag] = 0.0
    if carry[10 * n] > 0.5:
        _fast_model(carry, n, C, d_th, pitch, link, mass, com, inertia, mask, work, xp)
        for k in range(10 * n):
            key[k] = carry[k]
        w64[tag] = 1.0


class FastRobustPolicy:
    """One arm's decisions of a robust export (``export_robust``) at low latency: observer,
    goal integrator, the student's network and the correction in one compiled call
    (``_fast_decide``: the observer in float64 scalar code through ``plant.scalar``'s step, the
    network in float32, its weights read from the export), so a decision costs one native call.
    ``self.student`` keeps the student's folded ONNX graph (``policy.export_folded``) as the
    reference.  Same signature as the exported graph; ``step(obs [D], carry [C]) -> (action [2N],
    carry_next [C])`` in numpy for one arm, and ``__call__(obs [B, D], carry [B, C])`` row by row
    (``stateful``, ``initial_carry``, for ``eval.protocol.PolicyAdapter``).  ``student``: an
    ``.onnx`` to run instead of the compiled network (e.g. an int8 variant of the same network,
    through ONNX Runtime; score it in closed loop).  threads: ONNX Runtime intra-op threads (the
    ``student`` graph)."""

    stateful = True

    def __init__(self, path, threads: int = 1, student=None):
        import tempfile
        from pathlib import Path

        import numpy as np

        from .plant import presets
        from .plant.scalar import _pack
        from .policy import export_folded, load_policy

        actor, meta = student_from_robust_onnx(path)
        self.metadata, self.action_mode = meta, "normalized"
        rb = meta["robust"]
        if rb.get("observer") == "endpoint":
            raise ValueError(f"{path}: FastRobustPolicy runs the step observer's exports "
                             f"(observer=step); this file's is {rb.get('observer')!r}, whose "
                             "ONNX graph ONNX Runtime runs directly (load_policy)")
        p = presets(int(meta["N"]))
        self.p, self.n = p, p.n
        n = p.n
        self.carry_dim = int(meta["carry_dim"])
        self.obs_dim = int(meta["obs_dim"])
        self.d_s = int(rb["student_obs_dim"])
        self._mlp = None
        if student is None:  # the student's own network in compiled code (no runtime call)
            self._mlp = _mlp_arrays(actor)
            self._fpar, self._ipar, self._wf = _fast_pack(p, rb, self._mlp, self.obs_dim)
            self._tmp = tempfile.TemporaryDirectory()  # its folded ONNX graph, for reference
            student = Path(self._tmp.name) / "student_folded.onnx"
            export_folded(actor, student)
        self.student = load_policy(student, threads=threads)
        # the separate calls, for a ``student`` graph run by ONNX Runtime between them
        mask = np.zeros(2 * n)
        mask[0::2] = 1.0
        if rb["channels"] == "all":
            mask[1::2] = 1.0
        self._obs_args = (n, *_pack(p), mask,
                          np.array([p.dt / rb["T_o"], p.dt / rb["T_o_bellows"]] * n),
                          np.array([p.tau_max, p.area * p.P_max] * n), float(rb["jump_limit"]),
                          float(p.dt))
        self._goal_args = (n, self.d_s, int(rb["p_ee"][0]), int(rb["p_goal"][0]),
                           p.dt / rb["T_i"] if rb["T_i"] > 0 else 0.0, float(rb["gate"]),
                           float(rb["w_max"]))
        self._o_s, self._w = np.zeros((1, self.d_s), np.float32), np.zeros(3)
        self._post_args = (n, p.tau_max, p.P_max, p.area, p.V_dead, p.kappa, p.P_atm, p.RgT,
                           p.mdot_max, float(rb["lambda_P"]))
        self._x, self._d = np.zeros(6 * n), np.zeros(2 * n)
        self._work = np.zeros(21 * n)
        self._a = np.zeros(2 * n)
        self.step(np.zeros(self.obs_dim), np.zeros(self.carry_dim))  # compile / load

    def initial_carry(self, batch: int):
        return torch.zeros(int(batch), self.carry_dim, dtype=torch.float64)

    def step(self, obs, carry):
        """obs [D], carry [C] (numpy float) -> (action [2N] float32, carry_next [C] float64)."""
        a, out = np.empty(2 * self.n, np.float32), np.empty(self.carry_dim)
        # the common case (1-D float64 arrays, the compiled network) goes straight to the one
        # compiled call, which checks the widths itself: each conversion or check in Python
        # costs ~0.1-1 us here, against a ~25 us decision
        if (self._mlp is not None and type(obs) is np.ndarray and type(carry) is np.ndarray
                and obs.dtype is _F64 and carry.dtype is _F64 and obs.ndim == 1
                and carry.ndim == 1):
            if _fast_decide(obs, carry, self._fpar, self._ipar, self._wf, a, out) == 0:
                return a, out
        obs = np.ascontiguousarray(obs, dtype=np.float64).reshape(-1)
        carry = np.ascontiguousarray(carry, dtype=np.float64).reshape(-1)
        if obs.shape[0] != self.obs_dim or carry.shape[0] != self.carry_dim:
            raise ValueError(f"FastRobustPolicy.step: obs {obs.shape[0]} and carry "
                             f"{carry.shape[0]} entries; allowed: {self.obs_dim} and "
                             f"{self.carry_dim}")
        if self._mlp is not None:
            _fast_decide(obs, carry, self._fpar, self._ipar, self._wf, a, out)
            return a, out
        _fast_pre(obs[obs.shape[0] - 5 * self.n:], carry, *self._obs_args, self._x, self._d,
                  self._work)
        _fast_goal(obs, carry, *self._goal_args, self._o_s, self._w)
        a_s = self.student.run_one(self._o_s)[0].astype(np.float64)
        _fast_post(a_s, self._d, self._x, self._w, *self._post_args, self._a, out)
        a[:] = self._a
        return a, out

    def prepare(self, carry_next) -> None:
        """The observer's model step for the next decision, computed ahead: call it with the
        carry_next ``step`` returned, once the action is out.  The next ``step`` with that carry
        then only updates the estimate from the new measurement (its latency, observation to
        action, drops by the model step); its result is the same with or without this call."""
        import numpy as np

        if self._mlp is None:
            return
        c = np.ascontiguousarray(carry_next, dtype=np.float64).reshape(-1)
        if c.shape[0] != self.carry_dim:
            raise ValueError(f"FastRobustPolicy.prepare: carry of {c.shape[0]} entries; "
                             f"allowed: {self.carry_dim}")
        _fast_prepare(c, self._fpar, self._ipar)

    def __call__(self, obs, carry):
        import numpy as np

        o = np.asarray(obs.detach().cpu() if isinstance(obs, torch.Tensor) else obs, np.float64)
        c = np.asarray(carry.detach().cpu() if isinstance(carry, torch.Tensor) else carry,
                       np.float64)
        acts, carries = zip(*(self.step(o[b], c[b]) for b in range(o.shape[0])))
        return torch.from_numpy(np.stack(acts)), torch.from_numpy(np.stack(carries))


__all__ = ["FastRobustPolicy", "GATE_STUDENT", "RobustPolicy", "T_I_STUDENT",
           "T_O_BELLOWS_STUDENT", "T_O_STUDENT", "W_MAX_STUDENT", "carry_dim", "carry_layout",
           "export_robust", "robust_metadata", "student_from_robust_onnx"]
