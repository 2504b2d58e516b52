"""Named layouts of the state, the slow state and the observation (paper, "State-space model"):
one place that knows where each quantity sits, so no module re-derives it by index arithmetic.

* ``StateLayout(n)``: the plant state x [6N], per segment i
  ``[theta_i, theta_dot_i, L_i, L_dot_i, P_i, z_i]`` (rad, rad/s, m, m/s, Pa, -); named index
  lists ``theta``, ``theta_dot``, ``L``, ``L_dot``, ``P``, ``z``, ``q`` ([theta_i, L_i]
  interleaved, the generalized coordinates' order), ``qd`` ([theta_dot_i, L_dot_i]) and
  ``slow`` (the slow state's [theta, theta_dot, L, L_dot] per segment), and ``take(x, name)``.
* ``SlowLayout(n)``: the slow state x_slow [4N] of the two-timescale MPC and of the
  observation, per segment ``[theta_i, theta_dot_i, L_i, L_dot_i]``: ``q`` and ``qd`` inside it.
* ``ObsLayout(n, sincos, pressure, history_width, state)``: the observation's layout
  (``HybridArmEnv.obs_layout``), named slices of the observation vector [D] in this order, each
  block present only with its option:

========== ================= =================================================================
block      width             what
========== ================= =================================================================
x_slow     4N (5N sincos)    per segment [theta, theta_dot, L, L_dot] (rad, rad/s, m, m/s), or
                             [sin theta, cos theta, theta_dot, L, L_dot] with ``obs_sincos``
p_ee       3                 end-effector position (m), from the measured joints
p_goal     3                 goal position (m)
P          N                 chamber pressures / P_max (``obs_pressure``)
history    (H - 1) F         past frames [x_slow, a] (``history`` H > 1, F = ``frame_dim``)
x_meas     5N                measured [theta, theta_dot, L, L_dot, P] per segment (``obs_state``)
========== ================= =================================================================

``ObsLayout`` behaves as the mapping ``{name: slice}`` it always was (``layout["p_goal"]``,
``.items()``, the export metadata's ``obs_layout``) and adds attributes (``layout.p_goal``),
the width ``dim`` and ``x_slow_q``: the positions of q = [theta_i, L_i] inside x_slow (without
sincos), for code that reads joint coordinates off an observation.

``hybridrl.plant.dynamics.split_state`` / ``join_state`` convert x to and from its four parts
(the same order).  The scalar (numba) steps (``plant.scalar``, ``robust``) index x per element
in their loops in the same per-segment order.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from functools import cached_property

import torch

# the per-segment order of x (6 entries) and of x_slow (4 entries)
STATE_FIELDS = ("theta", "theta_dot", "L", "L_dot", "P", "z")
SLOW_FIELDS = ("theta", "theta_dot", "L", "L_dot")


@dataclass(frozen=True)
class _SegmentLayout:
    """Index lists of a state whose entries repeat per segment (``FIELDS`` each)."""

    n: int
    FIELDS = ()

    def __post_init__(self):
        if not (isinstance(self.n, int) and self.n >= 1):
            raise ValueError(f"n={self.n!r}: expected the number of segments, an integer >= 1")

    @property
    def width(self) -> int:
        return len(self.FIELDS) * self.n

    def indices(self, *fields: str) -> list[int]:
        """The positions of ``fields`` in every segment, segment by segment
        (``indices("L", "L_dot", "P")``: each bellows' length, rate and pressure)."""
        k = [self.FIELDS.index(f) for f in fields]
        return [len(self.FIELDS) * i + j for i in range(self.n) for j in k]

    def __getattr__(self, name: str):  # theta, L, ...: the field's index in every segment
        if name in type(self).FIELDS:
            return self.indices(name)
        raise AttributeError(name)

    @cached_property
    def q(self) -> list[int]:
        """[theta_0, L_0, theta_1, L_1, ...]: q [2N] in the generalized coordinates' order."""
        return self.indices("theta", "L")

    @cached_property
    def qd(self) -> list[int]:
        """[theta_dot_0, L_dot_0, ...]: q' [2N]."""
        return self.indices("theta_dot", "L_dot")

    def strided(self, name: str) -> slice:
        """One field of every segment as a strided slice (``x[..., lay.strided("P")]``: a view,
        and an in-place assignment without an index tensor)."""
        k = self.FIELDS.index(name)
        return slice(k, None, len(self.FIELDS))

    def take(self, x: torch.Tensor, name: str) -> torch.Tensor:
        """``x[..., index of name]``: x [..., width] -> [..., len(index)]."""
        if x.shape[-1] != self.width:
            raise ValueError(f"last dimension {x.shape[-1]}, expected {self.width} "
                             f"({len(self.FIELDS)}N, N = {self.n})")
        return x[..., getattr(self, name)]

    def segments(self, x: torch.Tensor) -> torch.Tensor:
        """x [..., width] -> [..., N, len(FIELDS)] (a view: one row per segment)."""
        return x.unflatten(-1, (self.n, len(self.FIELDS)))


@dataclass(frozen=True)
class StateLayout(_SegmentLayout):
    """The plant state x [6N] (module docstring)."""

    FIELDS = STATE_FIELDS

    @cached_property
    def slow(self) -> list[int]:
        """x_slow [4N] inside x: per segment [theta, theta_dot, L, L_dot]."""
        return self.indices(*SLOW_FIELDS)


@dataclass(frozen=True)
class SlowLayout(_SegmentLayout):
    """The slow state x_slow [4N] (module docstring)."""

    FIELDS = SLOW_FIELDS



GOAL_DIM = 3  # p_ee and p_goal: positions in the base frame (m)


class ObsLayout(Mapping):
    """Named slices of the observation (module docstring)."""

    def __init__(self, n: int, sincos: bool = False, pressure: bool = False,
                 history_width: int = 0, state: bool = False):
        self.n, self.sincos = int(n), bool(sincos)
        w = (5 if sincos else 4) * self.n
        blocks = [("x_slow", w), ("p_ee", GOAL_DIM), ("p_goal", GOAL_DIM)]
        if pressure:
            blocks.append(("P", self.n))
        if history_width:
            blocks.append(("history", int(history_width)))
        if state:
            blocks.append(("x_meas", 5 * self.n))
        self._slices, end = {}, 0
        for name, width in blocks:
            self._slices[name] = slice(end, end + width)
            end += width
        self.dim = end

    def __getitem__(self, name: str) -> slice:
        return self._slices[name]

    def __iter__(self):
        return iter(self._slices)

    def __len__(self) -> int:
        return len(self._slices)

    def __getattr__(self, name: str) -> slice:
        try:
            return self.__dict__["_slices"][name]
        except KeyError:
            raise AttributeError(name) from None

    def __repr__(self) -> str:
        inner = ", ".join(f"{k}=[{s.start}:{s.stop}]" for k, s in self._slices.items())
        return f"ObsLayout({inner})"

    @property
    def x_slow_q(self) -> list[int]:
        """Positions of q [theta_0, L_0, ...] inside the observation's x_slow (no sincos)."""
        if self.sincos:
            raise ValueError("x_slow with obs_sincos holds sin/cos theta, not theta")
        return SlowLayout(self.n).q
