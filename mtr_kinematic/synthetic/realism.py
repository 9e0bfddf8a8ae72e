"""The motion and observation knobs of the ``"womd"`` preset (:class:`MotionRealism`) and its named levels."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Dict


@dataclass(frozen=True)
class MotionRealism:
    """Knobs of the motion and observation model (all >= 0; ``clean()`` switches every one off).

    Attributes:
        position_jitter_m: median std (m) of the white xy noise on observed positions of moving tracks;
            each track draws its own std log-uniformly in [1/4, 4] x this value (pedestrians the same).
        heading_noise_rad: median std (rad) of the white noise on observed headings (pedestrians 3 x).
        velocity_noise_mps: median std (m/s) of the white noise on observed velocity components
            (pedestrians 0.6 x).
        static_noise_share: share of static (parked / standing-vehicle) tracks that get noise at all
            (at 1/4 of the moving-track level); the others are exactly still, as most in WOMD are.
        speed_variability: scale of drivers' desired-speed drift (an Ornstein-Uhlenbeck process of
            std 8 % of the base speed, time constant 4 s) and of the spread of driver parameters;
            0 gives constant desired speeds and identical drivers.
        lateral_wander_m: std (m) of the lateral offset from the lane centre, varying along the route
            (a sum of three sinusoids of wavelength 40-160 m); heading follows the wandering path.
        lane_change_prob: probability that a vehicle on a multi-lane street changes lanes there.
        pedestrian_model: ``"social"`` (body heading not tied to the velocity: OU yaw noise, standing
            people turn; sway while standing) or ``"kinematic"`` (heading = walking direction, no sway).
        outlier_rate: per-step probability of a velocity glitch (8 x the velocity noise at that step); a quarter
            of it is the rate at which a social pedestrian's heading estimate jumps by 0.6-pi rad for 1-3 steps
            (WOMD's pedestrian headings do).
    """

    position_jitter_m: float = 0.007
    heading_noise_rad: float = 0.0015
    velocity_noise_mps: float = 0.18
    static_noise_share: float = 0.3
    speed_variability: float = 1.0
    lateral_wander_m: float = 0.25
    lane_change_prob: float = 0.3
    pedestrian_model: str = "social"
    outlier_rate: float = 0.02

    def __post_init__(self) -> None:
        """Reject negative, non-finite or (for the shares and probabilities) > 1 values and unknown models."""
        for name in (
            "position_jitter_m",
            "heading_noise_rad",
            "velocity_noise_mps",
            "static_noise_share",
            "speed_variability",
            "lateral_wander_m",
            "lane_change_prob",
            "outlier_rate",
        ):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and value >= 0 and math.isfinite(value)):
                raise ValueError(f"MotionRealism.{name} must be a finite number >= 0, got {value!r}")
        if self.lane_change_prob > 1 or self.static_noise_share > 1 or self.outlier_rate > 1:
            raise ValueError("MotionRealism.lane_change_prob, static_noise_share and outlier_rate must be <= 1")
        if self.pedestrian_model not in ("social", "kinematic"):
            raise ValueError(
                f"MotionRealism.pedestrian_model must be 'social' or 'kinematic', got {self.pedestrian_model!r}"
            )

    @classmethod
    def clean(cls) -> "MotionRealism":
        """No observation noise, constant desired speeds, no wander, kinematic pedestrians."""
        return cls(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.3, "kinematic", 0.0)

    def scaled(self, factor: float) -> "MotionRealism":
        """Every noise / variability knob times ``factor`` (lane changes and pedestrian model kept)."""
        return replace(
            self,
            position_jitter_m=self.position_jitter_m * factor,
            heading_noise_rad=self.heading_noise_rad * factor,
            velocity_noise_mps=self.velocity_noise_mps * factor,
            speed_variability=self.speed_variability * factor,
            lateral_wander_m=self.lateral_wander_m * factor,
        )


REALISM_LEVELS: Dict[str, MotionRealism] = {
    "clean": MotionRealism.clean(),
    "womd": MotionRealism(),
    "noisy": MotionRealism().scaled(2.0),
}
"""Named realism settings: ``clean`` (smooth, noise-free), ``womd`` (default, sized to the real scenario)
and ``noisy`` (twice the noise)."""
