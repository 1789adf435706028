"""After the taught data ends: the servo holds its last sample.

A run is simulated, and its taught data written, up to a fixed settling time
past the plan (:data:`mk3s_gym.pipeline.SETTLE_TIME_S`).  The controller then
holds the last taught value ``u[-1]``, and the joints come to rest there, at
``fk(u[-1])``.  Where the compensator's output has settled by then (the usual
case) nothing more happens.  Where it has not (poles that ring near the Nyquist
rate of a long sample time, a very slow servo), the arm goes on moving after the
file ends, and may come to rest away from the path's end or leave the tube on
the way.  :func:`hold_response` simulates that hold until the joints are at
rest, and :class:`HoldResponse` says whether it keeps constraints (5)-(7) and
ends within the tolerance of the final waypoint.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .arm import fk
from .config import Task
from .kinematics import fk_velocity
from .metrics import SPEED_RTOL, polyline_distance
from .servo import ServoParams, simulate

FloatArray = NDArray[np.float64]

#: The joints count as at rest once every joint is within this of the held value (rad) and
#: slower than ``HOLD_REST_RAD`` per second: the end effector then moves well under a micrometre more.
HOLD_REST_RAD = 1.0e-9
#: The longest hold simulated (s): a servo still moving then is reported as not at rest.
MAX_HOLD_S = 600.0
#: Samples simulated per chunk of the hold (the check for rest runs between chunks).
HOLD_CHUNK = 4096


@dataclass(frozen=True)
class HoldResponse:
    """The arm after the taught data ends, holding its last sample.

    Attributes
    ----------
    at_rest : bool
        The joints came to rest (:data:`HOLD_REST_RAD`) within :data:`MAX_HOLD_S`.
    seconds : float
        Hold time simulated (s): until at rest, or :data:`MAX_HOLD_S`.
    rest_error_m : float
        Distance (m) of the rest position ``fk(u[-1])`` from the final waypoint.
    max_contour_error_m : float
        Largest distance (m) of the end effector from the path during the hold.
    max_speed_mps : float
        Largest end-effector speed (m/s) during the hold.
    saturated : bool
        Some joint's command exceeded its limit during the hold.
    satisfies : dict
        ``acceleration``, ``velocity``, ``tolerance`` (as the run's metrics: (5)-(7) during the hold)
        and ``end`` (at rest within the tolerance of the final waypoint).
    """

    at_rest: bool
    seconds: float
    rest_error_m: float
    max_contour_error_m: float
    max_speed_mps: float
    saturated: bool
    satisfies: dict[str, bool]

    @property
    def ok(self) -> bool:
        """Every entry of :attr:`satisfies` holds."""
        return all(self.satisfies.values())


def hold_response(task: Task, u: FloatArray, th: FloatArray, thd: FloatArray) -> HoldResponse:
    """Simulate the servo holding the last taught value after a run, until the joints are at rest.

    Parameters
    ----------
    task : Task
        The task run (its servo, arm, waypoints, rated velocity and tolerance).
    u : array_like, shape (N, 3)
        The run's taught data (rad); only ``u[-1]`` is held.
    th, thd : array_like, shape (N, 3)
        The run's joint angles (rad) and velocities (rad/s) at the start of each period; the hold
        starts from the last row, re-running the last period (its taught value is ``u[-1]`` too).

    Returns
    -------
    HoldResponse
    """
    u_end = np.asarray(u, dtype=float)[-1].copy()
    x0 = np.asarray(th, dtype=float)[-1].copy()
    x1 = np.asarray(thd, dtype=float)[-1].copy()
    servo: ServoParams = task.servo
    ts = servo.ts
    links = np.asarray(task.arm.links, dtype=float)
    waypoints = np.asarray(task.waypoints, dtype=float)
    # One row more than the periods counted: its state is the one after them, where the next chunk starts.
    chunk = np.tile(u_end, (HOLD_CHUNK + 1, 1))
    max_e = 0.0
    max_v = 0.0
    saturated = False
    seconds = 0.0
    at_rest = False
    max_chunks = max(1, math.ceil(MAX_HOLD_S / (ts * HOLD_CHUNK)))
    for _ in range(max_chunks):
        r = simulate(chunk, servo, th0=x0, thd0=x1)
        p, v = fk_velocity(r.th, r.thd, links)
        max_e = max(max_e, float(np.max(polyline_distance(p, waypoints))))
        max_v = max(max_v, float(np.sqrt(np.max(np.sum(v * v, axis=1)))))
        saturated = saturated or bool(np.any(r.saturated))
        seconds += HOLD_CHUNK * ts
        x0, x1 = r.th[-1].copy(), r.thd[-1].copy()
        if np.all(np.abs(x0 - u_end) <= HOLD_REST_RAD) and np.all(np.abs(x1) <= HOLD_REST_RAD):
            at_rest = True
            break
    rest_error = float(np.linalg.norm(fk(u_end, task.arm) - waypoints[-1]))
    satisfies = {
        "acceleration": not saturated,
        "velocity": max_v <= task.rated_velocity * (1.0 + SPEED_RTOL),
        "tolerance": max_e <= task.tolerance,
        "end": at_rest and rest_error <= task.tolerance,
    }
    return HoldResponse(at_rest, seconds, rest_error, max_e, max_v, saturated, satisfies)


def hold_message(task: Task, hold: HoldResponse) -> str | None:
    """One line on what breaks after the taught data ends, and what to change; None if nothing does."""
    if hold.ok:
        return None
    mm = 1e3
    what = []
    if not hold.at_rest:
        what.append(f"the arm is still moving {hold.seconds:.6g} s later")
    elif not hold.satisfies["end"]:
        what.append(f"the arm comes to rest {hold.rest_error_m * mm:.4g} mm from the final waypoint "
                    f"(tolerance {task.tolerance * mm:.4g} mm)")  # fmt: skip
    if not hold.satisfies["tolerance"]:
        what.append(f"(7) contour error {hold.max_contour_error_m * mm:.4g} mm > {task.tolerance * mm:.4g} mm")
    if not hold.satisfies["velocity"]:
        what.append(f"(6) speed {hold.max_speed_mps:.4g} m/s > v_r = {task.rated_velocity:.4g} m/s")
    if not hold.satisfies["acceleration"]:
        what.append("(5) a joint command saturates")
    return (
        "the taught data ends before the compensator's output has settled: holding its last sample, "
        + "; ".join(what)
        + "; choose compensator poles well inside 2/sample_time (the Tustin filter rings near it), a shorter "
        "sample_time or a faster servo (higher kp, kv)"
    )
