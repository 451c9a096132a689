"""The soak's inputs: the street with the fused scenes' domain shift, and a real bag to loop.

Street (``street_walk``): the node's map is the street TSDF-fused from simulated RGB-D
(``mcloc make-scene --kind street-fused``: sensor depth noise, holes, quantisation, the mapping
run's centimetre pose error, vertex colours), while the camera images are renders of the
original textured street through the camera-like ``domain_shift`` of the fused scenes' queries
(exposure, gamma, colour cast, vignetting, blur, noise; one independent draw per image, as
each query of a fused scene has). The camera walks the stretch the mapping run covered: 1.5 m
up at y = +1.5 m (the mapping run's first pass), looking left towards the facades 60 +- 15 deg
off the walking direction (the mapping run looked 5-85 deg off it), forwards along x over
``length_m`` and back in reverse, as a robot re-driving part of its mapped route. The stretch,
x in -8..-2 m, was chosen among the mapped ones for views of the facades (median depth 6 m; 14 %
of the view nearer than 3 m, e.g. a parked car) over a map with 10 % of the true surface empty
(x in -3..3 m: 4.4 m, 37 % near, 6 % empty; x in 2..8 m: 30-40 % empty).

Real bag (``sun3d_inputs``, ``BagTruth``): the SUN3D study-room mesh and a bag of its held-out
frames with odometry, made by ``mcloc mesh-from-rgbd`` and ``mcloc make-queries --bag`` as in
benchmarks/results.py (0.1 m / 5 deg priors, no prior covariance), plus ``--bag-odom-drift 1``.
"""
from __future__ import annotations

import bisect
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["StreetWalk", "street_fused", "walk_poses", "street_walk", "sun3d_inputs", "BagTruth"]

SUN3D_FRAMES = "sun3d_studyroom/fragment-2-rgbd-frames"
ROAD_Y_M = 1.5        # the fused street's first mapping pass runs along y = +1.5 m
EYE_HEIGHT_M = 1.5
LOOK_LEFT_DEG = 60.0  # camera yaw off the walking direction (towards the +y facades)
SWEEP_DEG = 15.0      # ... +- this, over one leg
PITCH_DEG = 5.0       # camera pitch (up), as the mapping run (0-10 deg)
WALK_CENTRE_X_M = -5.0  # the walk's middle: facades 6 m away (median depth), 10 % of their surface unmapped


@dataclass
class StreetWalk:
    """The street soak's scene: map and camera of one loop of the walk.

    map_mesh: what the node localizes against (fused); truth_mesh: what the camera sees;
    cams: (N, 4, 4) world_from_cam of the N images of one loop (OpenCV axes); bases: (N, 4, 4)
    world_from_base; base_from_cam: (4, 4) the fixed extrinsic; rgb: (N, H, W, 3) uint8."""

    map_mesh: Path
    truth_mesh: Path
    cams: np.ndarray
    bases: np.ndarray
    base_from_cam: np.ndarray
    rgb: np.ndarray
    camera: object
    map_holes_share: float   # share of the true surface the fused map leaves empty at 8 walk poses


def street_fused(work: Path, seed: int = 0) -> Path:
    """WORK/street-fused (``mcloc make-scene --kind street-fused``, defaults), made if missing;
    returns the folder (mesh.ply: fused map, mesh_truth.glb: the textured street)."""
    out = Path(work) / "street-fused"
    if not (out / "scene.json").exists():
        cmd = [sys.executable, "-m", "mcloc_ros.cli", "make-scene", "--kind", "street-fused", "--out", str(out),
               "--seed", str(seed), "--n-queries", "4", "--no-progress", "--overwrite"]
        print("making the fused street (a few minutes): " + " ".join(cmd[2:]), flush=True)
        subprocess.run(cmd, check=True)
    return out


def walk_poses(n_leg: int, length_m: float, x0_m: float = WALK_CENTRE_X_M) -> tuple[np.ndarray, np.ndarray]:
    """(2 n_leg, 4, 4) world_from_base and the (4, 4) base_from_cam of the walk: the base
    level at z = 0 on y = ROAD_Y_M, heading +x (yawing +- SWEEP_DEG), from ``x0_m - length/2``
    to ``x0_m + length/2`` and back in reverse; the camera EYE_HEIGHT_M up, LOOK_LEFT_DEG left,
    PITCH_DEG up."""
    from mcloc_ros.geometry import make_pose, rotvec_to_matrix

    if n_leg < 2 or not length_m > 0:
        raise ValueError(f"invalid walk: {n_leg} frames a leg over {length_m} m")
    u = np.linspace(0.0, 1.0, n_leg)
    s = np.concatenate([u, u[::-1]])
    x = x0_m - length_m / 2 + length_m * s
    yaw = np.deg2rad(SWEEP_DEG) * np.sin(2 * np.pi * s)
    bases = make_pose(rotvec_to_matrix(np.stack([np.zeros_like(yaw), np.zeros_like(yaw), yaw], -1)),
                      np.stack([x, np.full_like(x, ROAD_Y_M), np.zeros_like(x)], -1))
    # Camera axes (OpenCV: x right, y down, z forward) in the base (x forward, y left, z up),
    # looking along base +x, then turned left about z and up about the camera's x.
    cam_in_base = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    yaw_c = rotvec_to_matrix(np.array([0.0, 0.0, np.deg2rad(LOOK_LEFT_DEG)]))
    pitch = rotvec_to_matrix(np.array([-np.deg2rad(PITCH_DEG), 0.0, 0.0]))  # about camera x: up
    E = make_pose(yaw_c @ cam_in_base @ pitch, [0.0, 0.0, EYE_HEIGHT_M])
    return bases, E


def street_walk(work: Path, image_hz: float, speed_mps: float, width: int, height: int, length_m: float = 6.0,
                seed: int = 0, shift_strength: float = 1.0) -> StreetWalk:
    """The street soak's map, walk and camera images (see the module docstring)."""
    from mcloc_ros.geometry import invert_pose
    from mcloc_ros.render import Renderer
    from mcloc_ros.scenes import default_camera, domain_shift
    from mcloc_ros.scenes.fused import fused_mesh_checks

    d = street_fused(work, seed)
    n_leg = int(round(length_m / speed_mps * image_hz))
    bases, E = walk_poses(n_leg, length_m)
    cams = bases @ E
    cam = default_camera(width, height)
    print(f"rendering {len(cams)} images of {width}x{height} from the textured street, domain shift "
          f"{shift_strength:g} ...", flush=True)
    with Renderer(d / "mesh_truth.glb") as r:
        rgb = np.concatenate([r.render(invert_pose(cams[i:i + 60]), cam).rgb for i in range(0, len(cams), 60)])
    rgb = np.stack([domain_shift(im, np.random.default_rng([seed, 7, k]), shift_strength) for k, im in enumerate(rgb)])
    probe = cams[np.linspace(0, n_leg - 1, 8).astype(int)]
    checks = fused_mesh_checks(d / "mesh_truth.glb", d / "mesh.ply", probe, cam, 8.0)
    return StreetWalk(d / "mesh.ply", d / "mesh_truth.glb", cams, bases, E, rgb, cam, float(checks["holes_share"]))


def sun3d_inputs(work: Path, data: Path, mesh: Path | None = None) -> tuple[Path, Path]:
    """(mesh, bag) of the real-bag soak: ``mesh`` (or WORK/sun3d/mesh.ply, fused as
    benchmarks/results.py does) and WORK/sun3d/loop/bag (its held-out frames, 0.1 m / 5 deg
    priors without covariance, odometry with make-bag's drift), made where missing."""
    work = Path(work)
    if mesh is None:
        mesh = work / "sun3d" / "mesh.ply"
        if not mesh.exists():
            _run(["mesh-from-rgbd", "--frames", str(Path(data) / SUN3D_FRAMES), "--out", str(mesh),
                  "--exclude-every", "5", "--no-progress"])
    mesh = Path(mesh)
    out = work / "sun3d" / "loop"
    if not (out / "bag" / "metadata.yaml").exists():
        _run(["make-queries", "--mesh-info", f"{mesh}.json", "--out", str(out), "--trans-m", "0.1", "--rot-deg", "5",
              "--no-prior-covariance", "--bag", "--bag-odom-drift", "1", "--no-progress", "--overwrite"])
    return mesh, out / "bag"


def _run(args: list[str]) -> None:
    print("mcloc " + " ".join(args), flush=True)
    subprocess.run([sys.executable, "-m", "mcloc_ros.cli", *args], check=True)


class BagTruth:
    """Ground truth of a bag played with ``mcloc play --loop --loop-stamps continue``: a
    published stamp -> the recorded frame (loop k shifts stamps by k * period, see
    ``play.loop_period_ns``) -> its /ground_truth pose (world_from_cam)."""

    def __init__(self, bag: Path, topics: list[str]) -> None:
        from mcloc_ros.bagio import iter_raw, read_sequence
        from mcloc_ros.tools.play import loop_period_ns

        seq = read_sequence(bag)
        self.frames = seq.frames
        self.gt = {p.stamp_ns: p.world_from_cam for p in seq.ground_truth}
        self.stamps = [f.stamp_ns for f in seq.frames]
        self.priors = sorted(seq.priors, key=lambda p: p.stamp_ns)
        last_of: dict[str, int] = {}
        gaps: dict[str, list[int]] = {}
        first = last = None
        for m in iter_raw(bag, topics):   # what the player reads: the period it computes
            first = m.timestamp_ns if first is None else first
            last = m.timestamp_ns
            if m.topic in last_of:
                gaps.setdefault(m.topic, []).append(m.timestamp_ns - last_of[m.topic])
            last_of[m.topic] = m.timestamp_ns
        if first is None:
            raise ValueError(f"bag '{bag}' has none of the topics {topics}")
        self.first_ns = int(first)
        self.period_ns = loop_period_ns(first, last, gaps)

    def recorded(self, stamp_ns: int) -> tuple[int, int]:
        """(loop, recorded stamp) of a published stamp."""
        k = (int(stamp_ns) - self.first_ns) // self.period_ns
        return int(k), int(stamp_ns) - int(k) * self.period_ns

    def frame_index(self, stamp_ns: int) -> int | None:
        """Index of the recorded image of a published stamp (within 1 ms), else None."""
        _, s = self.recorded(stamp_ns)
        i = bisect.bisect_left(self.stamps, s)
        for j in (i - 1, i):
            if 0 <= j < len(self.stamps) and abs(self.stamps[j] - s) <= 1_000_000:
                return j
        return None

    def truth(self, stamp_ns: int) -> np.ndarray | None:
        """world_from_cam of the frame at a published stamp, else None."""
        j = self.frame_index(stamp_ns)
        if j is None:
            return None
        T = self.gt.get(self.stamps[j])
        return T if T is not None else self.frames[j].gt_world_from_cam

    def next_prior(self, stamp_ns: int) -> tuple[int, np.ndarray, np.ndarray | None] | None:
        """The bag's prior of the image after the one at a published stamp, as (published stamp,
        world_from_cam, covariance or None), for a prior that must arrive before its image."""
        j = self.frame_index(stamp_ns)
        if j is None:
            return None
        k, _ = self.recorded(stamp_ns)
        j += 1
        if j == len(self.stamps):
            j, k = 0, k + 1
        return self._prior_of(j, k)

    def first_prior(self) -> tuple[int, np.ndarray, np.ndarray | None] | None:
        """The bag's prior of its first image (as :meth:`next_prior`), to send before playing."""
        return self._prior_of(0, 0) if self.stamps else None

    def _prior_of(self, j: int, k: int) -> tuple[int, np.ndarray, np.ndarray | None] | None:
        s = self.stamps[j]
        for p in self.priors:
            if abs(p.stamp_ns - s) <= 1_000_000:
                return s + k * self.period_ns, p.world_from_cam, p.covariance
        return None
