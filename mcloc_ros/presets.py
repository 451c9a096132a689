"""Refiner configurations and the named presets of the three use cases.

Every setting is a field of a frozen dataclass with its unit in the name; ``to_flat()`` and
``replace_flat()`` map them one to one onto flat dotted keys (``stages.0.steps``,
``beams``) as used by ROS parameters and YAML, and unknown keys are an error.

Presets (see docs/ALGORITHM.md; noise scales are for a prior of the stated quality and are
rescaled from the prior covariance when one is given):
    standalone  prior from image retrieval (metres, tens of degrees): deep -> mid -> fine, then
                Gauss-Newton from the fine beams' poses, then each result restarted by Gauss-Newton
                down the levels again from 3 starts about it (as refine polishes a pose).
    tracking    prior from odometry or constant velocity (centimetres to decimetres): mid -> fine,
                few steps, then Gauss-Newton from the fine beams' poses.
    refine      post-processing of a good pose (up to about 0.1 m / 5 deg): Gauss-Newton as ``align``,
                with a start uncertainty of 0.1 m / 5 deg, 3 starts and more steps.
    align       prior from odometry (centimetres, a degree or two): Gauss-Newton on the features,
                coarse -> mid -> fine, 2 starts, one render per start and step (``optimizer: align``).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

__all__ = ["ConfError", "StageConf", "RefinerConf", "PRESETS", "get_preset", "preset_names"]

LEVELS = ("coarse", "mid", "fine")
OPTIMIZERS = ("beams", "align")


class ConfError(ValueError):
    """A configuration key or value is invalid."""


@dataclass(frozen=True)
class StageConf:
    """One coarse-to-fine stage: feature level, working resolution, step budget and stop rule.

    Each beam adapts its own noise (``search.ESBeam``); a stage only sets where it starts:
    at a stage start the beam's step size is multiplied by ``widen_factor`` and raised until
    its noise moves the image by ``start_spread_px`` (a restart: the new level re-explores
    about one feature cell of the last level around the pose that level found). The stage ends
    after ``steps`` steps, or earlier (but not before ``min_steps``) once every beam's noise
    moves the image by less than ``stop_spread_px`` pixels at this stage's resolution.
    """

    steps: int = 20                  # most steps of this stage
    level: str = "coarse"            # feature level: coarse (stride 16), mid (8), fine (4)
    extra_levels: str = ""           # shallower levels added to the score, comma-separated (free: the same pass)
    short_side_px: int = 120         # working image short side, pixels
    candidates_per_beam: int = 12    # candidates drawn per beam and step
    widen_factor: float = 1.0        # step size x this at the stage start (1: carry on as the last stage ended)
    start_spread_px: float = 0.0     # ... and at least this image motion at the stage start (px, this stage's resolution)
    min_steps: int = 3               # steps before the early stop may end the stage
    stop_spread_px: float = 0.0      # early stop when every beam's noise moves the image less than this (0: off)
    beams_kept: int = 0              # at the stage start only this many beams go on: those with the lowest scores
                                     # of the stage before (0: all of them; stages the beams search, after the
                                     # first; RefinerConf.last_stage_beams prunes the last one too)
    prune_at_step: int = 0           # before this step of the stage (0: never) only ``prune_to_beams`` beams go on:
    prune_to_beams: int = 0          # those with the lowest scores so far (successive halving within a stage)
    merge_within_px: float = 0.0     # at the stage start (after the first) a beam whose best pose moves the image
                                     # less than this from a better beam's (px, this stage's resolution) stops: one
                                     # hypothesis is searched once (0: never; among the beams that beams_kept and
                                     # last_stage_beams kept)
    image_shaped_beams: int = 0      # at the stage start this many beams (the last ones) take the noise shape that
                                     # moves the image equally in every direction (from the render's depth at its pose)
    restart_starts: int = 0          # a stage solved after the beams (RefinerConf.align_stages), one only: at its
                                     # start each beam's pose is joined by this many starts that move the image by
                                     # start_spread_px (directions drawn from the start uncertainty), and after the
                                     # last stage each beam keeps the lowest of its starts and of its pose before the
                                     # restart (when the stage before scored as the last one does; 0: no restart)
    map_triangles_per_px: float = 0.0  # detail budget of the candidates' renders: at most about this many triangles
                                     # per pixel of the stage's image (coarser levels of detail, the full mesh's colours
                                     # baked into them; 0: the renderer's distance rule). Every preset: 1.0

    @property
    def levels(self) -> tuple[str, ...]:
        """The levels the stage scores on: ``level`` first, then ``extra_levels``."""
        extra = tuple(v.strip() for v in self.extra_levels.split(",") if v.strip())
        return tuple(dict.fromkeys((self.level,) + extra))

    def validate(self, where: str) -> None:
        if self.level not in LEVELS:
            raise ConfError(f"{where}.level: {self.level!r} is not one of {', '.join(LEVELS)}")
        for v in self.levels:
            if v not in LEVELS:
                raise ConfError(f"{where}.extra_levels: {v!r} is not one of {', '.join(LEVELS)}")
            if LEVELS.index(v) < LEVELS.index(self.level):
                raise ConfError(f"{where}.extra_levels: {v!r} is deeper than the stage's level {self.level!r} "
                                "(only shallower levels come from the same pass)")
        if int(self.beams_kept) < 0:
            raise ConfError(f"{where}.beams_kept: must be >= 0, got {self.beams_kept!r}")
        for name in ("prune_at_step", "prune_to_beams"):
            if int(getattr(self, name)) < 0:
                raise ConfError(f"{where}.{name}: must be >= 0, got {getattr(self, name)!r}")
        if self.prune_at_step > 0 and self.prune_to_beams < 1:
            raise ConfError(f"{where}.prune_to_beams: must be >= 1 when prune_at_step is set "
                            f"({self.prune_at_step}), got {self.prune_to_beams!r}")
        if int(self.restart_starts) != self.restart_starts or not 0 <= self.restart_starts <= 16:
            raise ConfError(f"{where}.restart_starts: must be an integer in [0, 16], got {self.restart_starts!r}")
        if int(self.image_shaped_beams) < 0:
            raise ConfError(f"{where}.image_shaped_beams: must be >= 0, got {self.image_shaped_beams!r}")
        for name in ("steps", "short_side_px", "min_steps"):
            if int(getattr(self, name)) < 1:
                raise ConfError(f"{where}.{name}: must be >= 1, got {getattr(self, name)!r}")
        if int(self.candidates_per_beam) < 4:
            raise ConfError(f"{where}.candidates_per_beam: must be >= 4, got {self.candidates_per_beam!r}")
        for name in ("widen_factor", "start_spread_px", "stop_spread_px", "map_triangles_per_px", "merge_within_px"):
            v = float(getattr(self, name))
            if not (v >= 0.0 and v < 1e6):
                raise ConfError(f"{where}.{name}: must be a finite value >= 0, got {v!r}")
        if not self.widen_factor > 0:
            raise ConfError(f"{where}.widen_factor: must be > 0, got {self.widen_factor!r}")


@dataclass(frozen=True)
class RefinerConf:
    """Beams of adaptive search over a sequence of stages, and how the result is judged.

    Search space: without a prior covariance the start is taken to be off by
    ``default_trans_std_m`` per horizontal axis, ``default_vert_std_m`` along the up axis and
    ``default_rot_std_deg`` per rotation axis (standard deviations); a prior covariance
    replaces them (each std at least ``min_prior_trans_std_m`` / ``min_prior_rot_std_deg``).
    Each beam's noise may grow to ``sigma_max`` times those.
    """

    stages: tuple[StageConf, ...] = field(default_factory=lambda: (StageConf(),))
    optimizer: str = "beams"          # beams: adaptive search with candidates (search.py); align: Gauss-Newton on the
                                      # features, one render per start and step, for starts within the features'
                                      # basin (align.py: total_beams starts; stage 0's start_spread_px places the
                                      # extra starts, a stage's stop_spread_px is the step's image motion that ends
                                      # it; candidates and the beams' noise settings do not apply)
    align_stages: int = 0             # with optimizer beams: the last this many stages solve for the pose by Gauss-
                                      # Newton from each beam's best pose instead of searching on (as optimizer
                                      # align: a stage's steps, min_steps and stop_spread_px read as there;
                                      # candidates and noise settings do not apply); 0: the beams search throughout
    beams: int = 3                    # independent beams (multi-hypothesis)
    default_trans_std_m: float = 0.5  # start uncertainty without a prior covariance (per horizontal axis)
    default_vert_std_m: float = 0.1   # ... along the up axis
    default_rot_std_deg: float = 15.0  # ... per rotation axis
    min_prior_trans_std_m: float = 0.01  # floor of a prior covariance's position std
    min_prior_rot_std_deg: float = 0.5   # floor of a prior covariance's rotation std
    sigma_max: float = 3.0            # largest noise, in units of the start uncertainty
    start_caps_px: str = ""           # a portfolio of start widths: one group of ``beams`` beams per comma-separated
                                      # cap on the first stage's starting noise, in px of image motion at its
                                      # resolution (0: uncapped, the start uncertainty's width); the success rule
                                      # widens capped noise from there ("": one uncapped group)
    last_stage_beams: int = 0         # beams carried into the last stage the beams search (and the solved stages after
                                      # it): those with the lowest scores (0: all)
    step_damping: float = 0.5         # damping of the noise's success-rule adaptation (smaller: faster)
    search_gate_chi2: float = 0.0     # candidates beyond this Mahalanobis distance^2 from the start under the
                                      # start uncertainty are not scored (0: no gate; 22.46: 99.9 % of 6 dof)
    pivot_search: bool = True         # centre steps turn the camera to keep the scene's centre in view
    restart_lost_beams: bool = False  # at stage ends, restart beams far worse than the winner from its pose
    cov_image_sigma_deg: float = 0.25  # image-space accuracy of a match on a real mesh (angle): the covariance
    map_accuracy_m: float = 0.01      # the map's own accuracy: a floor on the position std (and its turn at the scene's depth)
    cov_floor_rot_deg: float = 0.05   # floor on the rotation std
    min_coverage: float = 0.2         # converged needs the map to cover this share of the image at the result
    converge_spread_px: float = 2.0   # converged needs the winning beam's noise below this at the last stage (px)
    max_prior_chi2: float = 22.46     # converged needs the result within this Mahalanobis distance^2 of the start
                                      # under the start uncertainty (22.46: 99.9 % of 6 dof; 0: no check)
    max_score: float = 4.0            # converged also needs score <= this (4 = any score passes)
    ambiguity_rel_score: float = 0.02  # another beam's minimum outside the winner's ellipsoid whose score is within
                                      # this share of the winner's is as good (the score's ripples along real paths
                                      # reach about 2 %): the result is ambiguous, not converged
    join_minima_within_m: float = 0.0   # ... unless it lies this close to the winner (position, m) ...
    join_minima_within_deg: float = 0.0  # ... and this close (rotation, deg): then the minimum joins the covariance's
                                      # spread (which then reaches it) instead of making the result ambiguous (0:
                                      # never, the default: on TUM from 1 m it also published a wrong landing whose
                                      # rival lay 3 cm away in the same wrong basin, docs/DECISIONS.md#join-minima)
    ridge_probes: int = 3             # ... unless no ridge parts them: poses probed on the straight path between
                                      # the two (0: none); a path where no probe scores worse than the worse end is
                                      # one valley, whose length joins the covariance
    min_agree: int = 1                # converged needs this many beams, the winner included, to end inside the
                                      # winner's 99 % ellipsoid or in one valley with it (1: the winner alone)
    minimum_probe_px: float = 0.0     # Gauss-Newton results (align, align_stages): converged needs every pose this
                                      # many px of image motion away along each of the 6 pose axes, both ways, to
                                      # score above the result at the last stage (a minimum, not a stall on a flat
                                      # stretch of the score; 12 renders; 0: no probes)
    cov_probe_sigma: float = 0.0      # Gauss-Newton results: converged needs the poses this many standard deviations of
                                      # the result's covariance away along each of its principal axes, both ways (its
                                      # sigma points), to score above the result at the last stage: the covariance
                                      # promises that the truth lies about the result, so no pose inside it may score
                                      # lower (12 renders; 0: no probes)

    def __post_init__(self) -> None:
        object.__setattr__(self, "stages", tuple(
            s if isinstance(s, StageConf) else StageConf(**s) for s in self.stages))
        if not self.stages:
            raise ConfError("stages: at least one stage is needed")
        for i, s in enumerate(self.stages):
            s.validate(f"stages.{i}")
        if self.stages[0].merge_within_px:
            raise ConfError(f"stages.0.merge_within_px: {self.stages[0].merge_within_px!r}, but the first stage's "
                            "beams all start at the prior (only the later stages' starts merge beams; 0 there)")
        if self.beams < 1:
            raise ConfError(f"beams: must be >= 1, got {self.beams!r}")
        for name in ("default_trans_std_m", "default_vert_std_m", "default_rot_std_deg", "min_prior_trans_std_m",
                     "min_prior_rot_std_deg", "sigma_max", "step_damping", "cov_image_sigma_deg", "map_accuracy_m",
                     "cov_floor_rot_deg", "converge_spread_px"):
            v = getattr(self, name)
            if not (v > 0 and v < 1e6):
                raise ConfError(f"{name}: must be a finite value > 0, got {v!r}")
        if self.optimizer not in OPTIMIZERS:
            raise ConfError(f"optimizer: {self.optimizer!r} is not one of {', '.join(OPTIMIZERS)}")
        if int(self.align_stages) != self.align_stages or not 0 <= self.align_stages < len(self.stages):
            raise ConfError(f"align_stages: must be an integer in [0, {len(self.stages) - 1}] (stages less one: the "
                            f"first stage searches), got {self.align_stages!r}")
        if self.align_stages and self.optimizer != "beams":
            raise ConfError(f"align_stages: {self.align_stages} needs optimizer beams (whose stages hand it their "
                            f"poses), got optimizer {self.optimizer!r}")
        restarts = [i for i, s in enumerate(self.stages) if s.restart_starts]
        for i in restarts:
            if self.optimizer != "beams" or i < self.searched_stages:
                raise ConfError(f"stages.{i}.restart_starts: {self.stages[i].restart_starts}, but stage {i} is not "
                                "solved after the beams (optimizer beams, align_stages: the last stages)")
        if len(restarts) > 1:
            raise ConfError(f"restart_starts: set on stages {restarts}; one stage restarts at most")
        self.start_caps()  # raises on a bad list
        if self.last_stage_beams < 0:
            raise ConfError(f"last_stage_beams: must be >= 0, got {self.last_stage_beams!r}")
        for name in ("search_gate_chi2", "max_prior_chi2", "join_minima_within_m", "join_minima_within_deg"):
            v = getattr(self, name)
            if not 0.0 <= v < 1e6:
                raise ConfError(f"{name}: must be a finite value >= 0, got {v!r}")
        if not 0.0 <= self.ambiguity_rel_score < 1.0:
            raise ConfError(f"ambiguity_rel_score: must lie in [0, 1), got {self.ambiguity_rel_score!r}")
        if not 0 <= self.ridge_probes <= 32 or int(self.ridge_probes) != self.ridge_probes:
            raise ConfError(f"ridge_probes: must be an integer in [0, 32], got {self.ridge_probes!r}")
        if not 1 <= self.min_agree <= 64 or int(self.min_agree) != self.min_agree:
            raise ConfError(f"min_agree: must be an integer in [1, 64], got {self.min_agree!r}")
        if self.min_agree > self.total_beams:
            raise ConfError(f"min_agree: {self.min_agree} beams cannot meet with only {self.total_beams} "
                            f"(beams {self.beams} x {len(self.start_caps())} start caps): nothing would converge")
        if not 0.0 <= self.minimum_probe_px <= 64.0:
            raise ConfError(f"minimum_probe_px: must lie in [0, 64] (px; 0: no probes), got {self.minimum_probe_px!r}")
        if self.minimum_probe_px and self.optimizer != "align" and not self.align_stages:
            raise ConfError(f"minimum_probe_px: {self.minimum_probe_px} needs a Gauss-Newton result (optimizer align "
                            f"or align_stages > 0); the beams' best pose is not at a minimum's bottom")
        if not 0.0 <= self.cov_probe_sigma <= 4.0:
            raise ConfError(f"cov_probe_sigma: must lie in [0, 4] (standard deviations; 0: no probes), "
                            f"got {self.cov_probe_sigma!r}")
        if self.cov_probe_sigma and self.optimizer != "align" and not self.align_stages:
            raise ConfError(f"cov_probe_sigma: {self.cov_probe_sigma} needs a Gauss-Newton result (optimizer align "
                            f"or align_stages > 0); the beams' best pose is not at a minimum's bottom")
        if not 0.0 <= self.min_coverage < 1.0:
            raise ConfError(f"min_coverage: must lie in [0, 1), got {self.min_coverage!r}")

    def start_caps(self) -> tuple[float, ...]:
        """The start caps (px) of the beam groups, one per group; (0.0,) without a list."""
        text = str(self.start_caps_px)
        items = [v.strip() for v in text.split(",")] if text.strip() else ["0"]
        caps = []
        for v in items:
            try:
                cap = float(v)
            except ValueError:
                cap = float("nan")
            if not 0.0 <= cap < 1e6:
                raise ConfError(f"start_caps_px: {v!r} in {text!r} is not a finite value >= 0 "
                                "(comma-separated px; 0: uncapped)")
            caps.append(cap)
        return tuple(caps)

    @property
    def total_beams(self) -> int:
        """Beams of the first stage: ``beams`` per start cap."""
        return self.beams * len(self.start_caps())

    @property
    def searched_stages(self) -> int:
        """Stages the beams search (the first ones); the ``align_stages`` after them are solved."""
        return len(self.stages) - self.align_stages

    def beams_only(self) -> "RefinerConf":
        """The same configuration without its solved stages: the beams' search alone (without the
        probes about a Gauss-Newton result, which a beam's best pose is not)."""
        return dataclasses.replace(self, align_stages=0, stages=self.stages[:self.searched_stages],
                                   minimum_probe_px=0.0, cov_probe_sigma=0.0)

    def stage_beams(self, i: int) -> int:
        """Beams that search in stage ``i`` from its start: all of them, less those pruned at the
        start of a later stage up to ``i`` (``StageConf.beams_kept``, not in the first stage) or
        within an earlier stage (``prune_at_step``, when its ``steps`` reach that step; after an
        early stop before it, the next stage's start prunes to this count), and the
        last stage the beams search (of two or more; the last but ``align_stages``) and the
        stages solved after it keep ``last_stage_beams`` when that is fewer."""
        n = self.total_beams
        for j, st in enumerate(self.stages[:min(i, self.searched_stages - 1) + 1]):
            if j > 0 and 0 < st.beams_kept < n:
                n = st.beams_kept
            if j < i and 0 < st.prune_at_step < st.steps and 0 < st.prune_to_beams < n:
                n = st.prune_to_beams
        last = self.searched_stages - 1
        if i >= last and last > 0 and 0 < self.last_stage_beams < n:
            return self.last_stage_beams
        return n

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


# Odometry-like priors (a few cm, a degree or two) solved for by Gauss-Newton on the features; only
# for frames with odometry (see docs/DECISIONS.md#align and #tracking-preset).
# Gauss-Newton's fine stage: up to 8 steps at the fine level @240 px. align's last stage, and the
# stage that the standalone and tracking presets solve after their beams (align_stages) and the
# refine preset ends with.
_SOLVED_FINE = StageConf(steps=8, level="fine", short_side_px=240, min_steps=3, stop_spread_px=0.1,
                         map_triangles_per_px=1.0)
# The refine preset's deeper stages (Gauss-Newton at the coarse and mid levels @120 px, from starts
# that move the coarse image by 8 px); the standalone preset restarts its beams' results with them.
_SOLVED_COARSE = StageConf(steps=6, level="coarse", short_side_px=120, min_steps=3, stop_spread_px=0.1,
                           start_spread_px=8.0, map_triangles_per_px=1.0)
_SOLVED_MID = StageConf(steps=8, level="mid", short_side_px=120, min_steps=3, stop_spread_px=0.1,
                        map_triangles_per_px=1.0)
_ALIGN = RefinerConf(
    optimizer="align",
    stages=(
        StageConf(steps=4, level="coarse", short_side_px=120, min_steps=3, stop_spread_px=0.1, start_spread_px=8.0,
                  map_triangles_per_px=1.0),
        StageConf(steps=5, level="mid", short_side_px=120, min_steps=3, stop_spread_px=0.1, map_triangles_per_px=1.0),
        _SOLVED_FINE,
    ),
    beams=2, default_trans_std_m=0.1, default_vert_std_m=0.03, default_rot_std_deg=2.0,
    converge_spread_px=1.0, ridge_probes=0, min_agree=2,
    # converged also needs the result to be a minimum: 12 probes 4 px away all score higher
    # (see docs/DECISIONS.md#minimum-probe).
    minimum_probe_px=4.0,
)

# Every stage renders at a detail budget of 1 triangle a pixel of its image, with baked colours
# (see docs/DECISIONS.md#detail-budget).
PRESETS: dict[str, RefinerConf] = {
    # Prior from image retrieval: decimetres to a metre, up to tens of degrees off. Deep
    # features first for a wide basin, then mid, then fine at twice the working resolution.
    "standalone": RefinerConf(
        stages=(
            StageConf(steps=20, level="coarse", extra_levels="mid", short_side_px=120, candidates_per_beam=12,
                      min_steps=5, stop_spread_px=1.5, map_triangles_per_px=1.0, prune_at_step=8, prune_to_beams=12),
            StageConf(steps=15, level="mid", extra_levels="fine", short_side_px=120, candidates_per_beam=12,
                      widen_factor=2.0, start_spread_px=16.0, min_steps=3, stop_spread_px=0.75, image_shaped_beams=2,
                      map_triangles_per_px=1.0, beams_kept=6),
            # The fine beams at 180 px, Gauss-Newton after them at 240 (see docs/DECISIONS.md#fine-stage).
            StageConf(steps=15, level="fine", short_side_px=180, candidates_per_beam=12, widen_factor=2.0,
                      start_spread_px=16.0, min_steps=3, stop_spread_px=0.75, map_triangles_per_px=1.0),
            # Then Gauss-Newton from each fine beam's best pose (see docs/DECISIONS.md#solved-fine).
            _SOLVED_FINE,
            # Then a restart of each result down the levels from 3 starts about it, as refine polishes a
            # pose; each beam keeps the lowest (see docs/DECISIONS.md#restart).
            dataclasses.replace(_SOLVED_COARSE, restart_starts=2),
            _SOLVED_MID,
            _SOLVED_FINE,
        ),
        # Two start widths of 12 beams, halved after 8 coarse steps, 6 into mid, 3 into fine (see
        # docs/DECISIONS.md#start-widths and #coarse-beams).
        beams=12, start_caps_px="0,24", last_stage_beams=3, align_stages=4,
        # Another beam's minimum within 6 % of the winner's score makes the result ambiguous (see
        # docs/DECISIONS.md#ambiguity).
        ambiguity_rel_score=0.06,
        # No pose one standard deviation away (the covariance's 12 sigma points) may score lower (see
        # docs/DECISIONS.md#sigma-points).
        cov_probe_sigma=1.0,
    ),
    # Prior from odometry between consecutive frames: centimetres to decimetres; the early stop ends
    # a stage once it has settled (see docs/DECISIONS.md#tracking-gn).
    "tracking": RefinerConf(
        stages=(
            StageConf(steps=15, level="mid", extra_levels="fine", short_side_px=120, candidates_per_beam=12,
                      min_steps=3, stop_spread_px=0.75, map_triangles_per_px=1.0),
            StageConf(steps=15, level="fine", short_side_px=240, candidates_per_beam=12, widen_factor=2.0,
                      min_steps=3, stop_spread_px=0.75, map_triangles_per_px=1.0),
            # Then Gauss-Newton from each beam's best pose, as in the standalone preset (see
            # docs/DECISIONS.md#tracking-gn).
            _SOLVED_FINE,
        ),
        align_stages=1,
        beams=2, default_trans_std_m=0.1, default_vert_std_m=0.03, default_rot_std_deg=2.0,
        # An as-good minimum within 10 cm / 5 deg joins the covariance instead of losing the frame (see
        # docs/DECISIONS.md#join-minima).
        join_minima_within_m=0.1, join_minima_within_deg=5.0,
    ),
    # Post-processing of a good pose (a structure-based localizer, a tracked pose), up to about
    # 0.1 m / 5 deg off: Gauss-Newton like ``align`` with this start uncertainty, 3 starts (2 must
    # meet), 6 + 8 + 8 steps; not for starts decimetres off (see docs/DECISIONS.md#refine).
    "refine": dataclasses.replace(
        _ALIGN, beams=3, default_vert_std_m=0.05, default_rot_std_deg=5.0,
        stages=(_SOLVED_COARSE, _SOLVED_MID, _SOLVED_FINE)),
    "align": _ALIGN,
}


def preset_names() -> list[str]:
    return list(PRESETS)


def get_preset(name: str) -> RefinerConf:
    """The named preset; ConfError naming the unknown name otherwise."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ConfError(f"unknown preset {name!r}; choose one of: {', '.join(PRESETS)}") from None
