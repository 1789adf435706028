"""The tunable settings of one task: the value every tuner, env and policy exchanges."""

from __future__ import annotations

from dataclasses import dataclass

from ..compensator import Poles


@dataclass(frozen=True)
class Settings:
    """The tunable settings of one task.

    Attributes
    ----------
    corner_velocity : tuple of float
        v_t per corner (m/s).
    poles : Poles
        Compensator poles (1/s).
    """

    corner_velocity: tuple[float, ...]
    poles: Poles

    def to_dict(self) -> dict[str, object]:
        return {
            "corner_velocity": list(self.corner_velocity),
            "poles": {"mu1": self.poles.mu1, "mu2": self.poles.mu2, "gamma": self.poles.gamma},
        }
