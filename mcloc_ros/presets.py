"""Refiner configurations and the named presets of the three use cases.

Every setting is a field of a frozen dataclass with its unit in the name; ``to_flat()`` and
``replace_flat()`` map them one to one onto flat dotted keys (``stages.0.steps``,
``beams``) as used by ROS parameters and YAML, and unknown keys are an error.

Presets (see ALGORITHM.md; noise scales are for a prior of the stated quality and are
rescaled from the prior covariance when one is given):
    standalone  prior from image retrieval (metres, tens of degrees): deep -> mid -> fine.
    tracking    prior from odometry (centimetres to decimetres): mid -> fine, few steps.
    refine      post-processing of a good pose: about 5 fine steps.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

__all__ = ["ConfError", "StageConf", "RefinerConf", "PRESETS", "get_preset", "preset_names"]

LEVELS = ("coarse", "mid", "fine")


class ConfError(ValueError):
    """A configuration key or value is invalid."""


@dataclass(frozen=True)
class StageConf:
    """One coarse-to-fine stage: feature level, working resolution and noise schedule."""

    steps: int = 20
    level: str = "coarse"          # feature level: coarse (stride 16), mid (8), fine (4)
    short_side_px: int = 120       # working image short side, pixels
    trans_std_m: float = 1.0       # horizontal std of the centre noise at the stage start
    vert_std_m: float = 0.1        # std along the up axis
    rot_max_deg: float = 8.0       # maximum rotation angle of the noise at the stage start
    kept_per_beam: int = 2         # elites kept unchanged per beam
    new_per_kept: int = 8          # perturbed candidates drawn around each elite per step
    restart_every: int = 0         # restart the linear noise decay every N steps (0: once per stage)

    def validate(self, where: str) -> None:
        if self.level not in LEVELS:
            raise ConfError(f"{where}.level: {self.level!r} is not one of {', '.join(LEVELS)}")
        for name in ("steps", "short_side_px", "kept_per_beam", "new_per_kept"):
            if int(getattr(self, name)) < 1:
                raise ConfError(f"{where}.{name}: must be >= 1, got {getattr(self, name)!r}")
        if self.restart_every < 0:
            raise ConfError(f"{where}.restart_every: must be >= 0, got {self.restart_every!r}")
        for name in ("trans_std_m", "vert_std_m", "rot_max_deg"):
            v = float(getattr(self, name))
            if not (v >= 0.0 and v < 1e6):
                raise ConfError(f"{where}.{name}: must be a finite value >= 0, got {v!r}")


@dataclass(frozen=True)
class RefinerConf:
    """Particle filter with beams over a sequence of stages."""

    stages: tuple[StageConf, ...] = field(default_factory=lambda: (StageConf(),))
    beams: int = 3                  # independent particle sets (multi-hypothesis)
    pool_every: int = 10            # steps between pooling the beams (and at stage ends)
    decay_floor: float = 0.3        # noise decays linearly to this fraction of the stage's start
    prior_scaled_noise: bool = True  # rescale all stage noise from the prior covariance if given
    prior_scale_min: float = 0.1    # clamp of that rescaling factor
    prior_scale_max: float = 3.0
    cov_window_steps: int = 3       # the last N steps' candidates form the covariance sample
    cov_temperature: float = 0.5    # score-weight temperature, in units of the sample's score spread
    cov_floor_trans_m: float = 0.01  # std floor added to the covariance against particle collapse
    cov_floor_rot_deg: float = 0.2
    converge_trans_m: float = 0.25  # converged: best pose stable and spread below these
    converge_rot_deg: float = 2.5
    converge_window_steps: int = 5
    max_score: float = 4.0          # converged also needs score <= this (4 = any score passes)

    def __post_init__(self) -> None:
        object.__setattr__(self, "stages", tuple(
            s if isinstance(s, StageConf) else StageConf(**s) for s in self.stages))
        if not self.stages:
            raise ConfError("stages: at least one stage is needed")
        for i, s in enumerate(self.stages):
            s.validate(f"stages.{i}")
        if self.beams < 1:
            raise ConfError(f"beams: must be >= 1, got {self.beams!r}")
        if not 0.0 <= self.decay_floor <= 1.0:
            raise ConfError(f"decay_floor: must lie in [0, 1], got {self.decay_floor!r}")
        if not 0.0 < self.prior_scale_min <= self.prior_scale_max:
            raise ConfError(f"prior_scale_min/max: need 0 < min <= max, got {self.prior_scale_min}, {self.prior_scale_max}")
        for name in ("cov_floor_trans_m", "cov_floor_rot_deg", "cov_temperature", "converge_trans_m",
                     "converge_rot_deg"):
            if not getattr(self, name) > 0:
                raise ConfError(f"{name}: must be > 0, got {getattr(self, name)!r}")
        for name in ("pool_every", "cov_window_steps", "converge_window_steps"):
            if getattr(self, name) < 1:
                raise ConfError(f"{name}: must be >= 1, got {getattr(self, name)!r}")

    @property
    def total_steps(self) -> int:
        return sum(s.steps for s in self.stages)

    def to_flat(self) -> dict[str, Any]:
        """Flat dotted keys -> values (``stages.N.<field>`` for the stages)."""
        flat: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            if f.name == "stages":
                for i, s in enumerate(self.stages):
                    for sf in dataclasses.fields(s):
                        flat[f"stages.{i}.{sf.name}"] = getattr(s, sf.name)
            else:
                flat[f.name] = getattr(self, f.name)
        return flat

    def replace_flat(self, updates: dict[str, Any]) -> "RefinerConf":
        """A copy with flat dotted keys replaced; unknown keys raise ConfError naming them."""
        known = self.to_flat()
        unknown = sorted(set(updates) - set(known))
        if unknown:
            raise ConfError(f"unknown refiner keys {unknown}; known keys: {', '.join(known)}")
        top: dict[str, Any] = {}
        stages = [dataclasses.asdict(s) for s in self.stages]
        for key, value in updates.items():
            ref = known[key]
            try:
                value = type(ref)(value) if not isinstance(ref, bool) else _as_bool(key, value)
            except (TypeError, ValueError) as err:
                raise ConfError(f"{key}: cannot use {value!r} as {type(ref).__name__}") from err
            if key.startswith("stages."):
                _, i, name = key.split(".", 2)
                stages[int(i)][name] = value
            else:
                top[key] = value
        return dataclasses.replace(self, stages=tuple(StageConf(**s) for s in stages), **top)


def _as_bool(key: str, value: Any) -> bool:
    if isinstance(value, bool):
        return value
    if isinstance(value, str) and value.lower() in ("true", "false"):
        return value.lower() == "true"
    raise ValueError(f"{key}: expected a boolean, got {value!r}")


PRESETS: dict[str, RefinerConf] = {
    # Prior from retrieval: metres and up to tens of degrees off. Deep features first for a wide
    # basin, then mid, then fine at full working resolution. About 2,000 renders. The vertical
    # noise is 1/10 of the horizontal in the wide first stage only: later stages must still be
    # able to remove the height error left by it (at 1/10 the street queries kept 10-15 cm of
    # vertical error; at about 1/2 they ended at 1-6 cm).
    "standalone": RefinerConf(
        stages=(
            StageConf(steps=20, level="coarse", short_side_px=120, trans_std_m=1.0, vert_std_m=0.1,
                      rot_max_deg=8.0, kept_per_beam=2, new_per_kept=8, restart_every=10),
            StageConf(steps=15, level="mid", short_side_px=120, trans_std_m=0.3, vert_std_m=0.1,
                      rot_max_deg=3.0, kept_per_beam=2, new_per_kept=6),
            StageConf(steps=15, level="fine", short_side_px=240, trans_std_m=0.08, vert_std_m=0.04,
                      rot_max_deg=0.8, kept_per_beam=1, new_per_kept=12),
        ),
        beams=3, pool_every=10,
    ),
    # Prior from odometry between consecutive frames: centimetres to decimetres.
    "tracking": RefinerConf(
        stages=(
            StageConf(steps=8, level="mid", short_side_px=120, trans_std_m=0.15, vert_std_m=0.05,
                      rot_max_deg=2.0, kept_per_beam=2, new_per_kept=8),
            StageConf(steps=8, level="fine", short_side_px=240, trans_std_m=0.05, vert_std_m=0.02,
                      rot_max_deg=0.7, kept_per_beam=1, new_per_kept=12),
        ),
        beams=2, pool_every=4, converge_trans_m=0.1, converge_rot_deg=1.0,
    ),
    # Post-processing of an accurate pose (e.g. from a structure-based localizer).
    "refine": RefinerConf(
        stages=(
            StageConf(steps=5, level="fine", short_side_px=240, trans_std_m=0.05, vert_std_m=0.02,
                      rot_max_deg=0.5, kept_per_beam=2, new_per_kept=8),
        ),
        beams=1, pool_every=5, converge_trans_m=0.1, converge_rot_deg=1.0, converge_window_steps=3,
    ),
}


def preset_names() -> list[str]:
    return list(PRESETS)


def get_preset(name: str) -> RefinerConf:
    """The named preset; ConfError naming the unknown name otherwise."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ConfError(f"unknown preset {name!r}; choose one of: {', '.join(PRESETS)}") from None
