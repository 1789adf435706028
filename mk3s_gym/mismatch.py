"""The gain-mismatch model: which servos the taught data may run on, drawn from a seed.

The compensator is designed for the task's nominal gains (``task.servo.kp``,
``task.servo.kv``).  The servo that runs the taught data (the *plant*,
:class:`~mk3s_gym.core.plant.Plant`) has, per joint j,

* ``Kp'_j = Kp_j (1 + delta_p,j)`` and ``Kv'_j = Kv_j (1 + delta_v,j)`` (1/s), each
  ``delta`` uniform in ``[-f, f]`` and drawn on its own (six draws per plant);
* a transport delay of ``d`` whole samples on the taught data (``d`` uniform over
  ``delays``; ``d ts`` seconds): the servo receives ``u[k - d]``.

The delay is a pure transport delay: the servo is time-invariant and starts at
rest at ``u[0]``, so it shifts the whole response by ``d ts`` and costs cycle
time (``d ts``, at most 4 ms here) and tracking error, not contour error or
saturation.  It is in the model because taught data does reach real servos
late; the gains are what matter.

:func:`draw_plants` draws M plants from ``np.random.default_rng([task_seed,
MISMATCH_STREAM])`` (None: ``[MISMATCH_STREAM]``), in a fixed order (per plant:
the three ``delta_p``, the three ``delta_v``, then the delay), so the draws of a
task are the same on every machine and do not depend on anything but the seed.
:func:`box_corners` is the fixed, seed-free set that ``mk3s tune --robust``
verifies on: corners of the gain box at the largest delay.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from .core.plant import Plant

#: Second entropy word of every plant draw, so that a task seed's plant draws and its task draw
#: (``np.random.default_rng(task_seed)``) are separate streams.
MISMATCH_STREAM = 0x6D69736D  # "mism"


@dataclass(frozen=True)
class MismatchParams:
    """The mismatch model (module docstring).

    Attributes
    ----------
    fraction : float
        f: each gain lies within ``(1 +- f)`` of its nominal value (dimensionless, 0 <= f < 1).
    delays : tuple of int
        The transport delays drawn from, uniformly (whole samples, >= 0).
    draws : int
        M: plants per task.
    """

    fraction: float = 0.2
    delays: tuple[int, ...] = (0, 1, 2)
    draws: int = 8

    def __post_init__(self) -> None:
        f = self.fraction
        if isinstance(f, bool) or not isinstance(f, (int, float)) or not (math.isfinite(f) and 0.0 <= f < 1.0):
            raise ValueError(f"fraction = {f!r} must be a number in [0, 1)")
        if not self.delays or any(isinstance(d, bool) or not isinstance(d, int) or d < 0 for d in self.delays):
            raise ValueError(f"delays = {self.delays!r} must be non-negative integers (samples), at least one")
        if isinstance(self.draws, bool) or not isinstance(self.draws, int) or self.draws < 1:
            raise ValueError(f"draws = {self.draws!r} must be a positive integer")


#: The model of ``mk3s_gym/RobustPath-v0``: gains within +-20 %, delays of 0, 1 or 2 samples, 8 draws.
ROBUST_V0_MISMATCH = MismatchParams()


def draw_plants(task_seed: int | None, params: MismatchParams = ROBUST_V0_MISMATCH) -> tuple[Plant, ...]:
    """The ``params.draws`` plants of a task (module docstring): a function of the seed alone.

    Parameters
    ----------
    task_seed : int or None
        The task's number (None: a task without one, e.g. the chapter's).
    params : MismatchParams

    Returns
    -------
    tuple of Plant
        ``params.draws`` plants, in draw order.
    """
    entropy = [MISMATCH_STREAM] if task_seed is None else [int(task_seed), MISMATCH_STREAM]
    rng = np.random.default_rng(entropy)
    f = float(params.fraction)
    out = []
    for _ in range(params.draws):
        dp = rng.uniform(-f, f, 3)
        dv = rng.uniform(-f, f, 3)
        d = params.delays[int(rng.integers(len(params.delays)))]
        # 1 + 0.0 is 1.0 exactly: with f = 0 every plant is the nominal one.
        out.append(Plant(tuple(float(1.0 + x) for x in dp), tuple(float(1.0 + x) for x in dv), int(d)))  # type: ignore[arg-type]
    return tuple(out)


def box_corners(fraction: float, delay_samples: int) -> tuple[Plant, ...]:
    """The 16 fixed plants ``mk3s tune --robust`` verifies on, all at ``delay_samples``.

    Every pattern of Kp scaled by ``1 - f`` or ``1 + f`` per joint (8: the joints'
    ramp lags ``1 / Kp'`` differ most at these, which bends the end effector off a
    line), each with every joint's Kv scaled by ``1 - f`` or by ``1 + f`` (2).  The
    four patterns with all joints alike are among them, so each joint meets all
    four corners of its own (Kp, Kv) box: the joints' commands, and so
    saturation, depend on their own gains only.  ``fraction = 0`` gives 16
    nominal plants (with the delay).
    """
    lo, hi = 1.0 - float(fraction), 1.0 + float(fraction)
    out = []
    for kp in itertools.product((lo, hi), repeat=3):
        for kv in (lo, hi):
            out.append(Plant(kp, (kv, kv, kv), int(delay_samples)))  # type: ignore[arg-type]
    return tuple(out)
