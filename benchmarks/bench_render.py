"""Renderer benchmark (issue 8): per-view time of the batched backend and of pyrender on the
same views, and the map-scale cost of the batched backend.

Meshes: the SUN3D fragment-2 mesh as a user gets it from mesh-from-rgbd (1 cm voxels, no
simplification; fused into --work on the first run), the synthetic street and room of
``mcloc make-scene`` (textured GLB), and the map case: the real mesh repeated on a 3x3 grid
(rooms side by side, a 0.5 m gap around the room's mesh and camera path), views in the centre
room. Views: particle-filter candidates, 48 around each of --poses true poses (held-out frames
for SUN3D, the queries' ground truth for the synthetic scenes), perturbed by 0.15 m / 5 deg.
Timing: rounds interleave the backends (the machine is shared); medians per view over rounds
and poses, ratios of medians measured in the same run. Also prints how well the two backends
agree (share of pixels within 8 grey levels, silhouettes and depth steps aside).

Detail: ``--triangles-per-px`` runs every measurement at each detail budget given (the
batched backend draws each view with at most about that many triangles per pixel, as every
preset's stages do at 1: ``StageConf.map_triangles_per_px``); 0 is the renderer's own distance
rule, without a budget. pyrender always draws full detail.

Visibility (``--visibility``, the map case): which chunks each view actually shows (the
renderer's chunk-id pass, at the distance rule's detail), and the triangles the budget rule
would draw if it drew only those instead of every chunk whose box meets the frustum: the most
that occlusion culling could save, for the room and for the map (triangle counts, not times).

    python benchmarks/bench_render.py [--work runs/bench_render] [--poses 4] [--rounds 3]
        [--sides 120 240] [--triangles-per-px 0 1] [--skip-map] [--map-pyrender] [--visibility]
        [--renderer-option budget_rule='"density"' --renderer-option chunk_halo=true ...]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import numpy as np  # noqa: E402
import trimesh  # noqa: E402
from tqdm import tqdm  # noqa: E402

from mcloc_ros.geometry import Camera, invert_pose, perturb_poses  # noqa: E402
from mcloc_ros.render import Renderer  # noqa: E402

CANDIDATES = 48
SUN3D_FUSE = ("mcloc mesh-from-rgbd --frames {frames} --intrinsics {intr} --out {out} --voxel-m 0.01 "
              "--exclude-every 5")


def _repo() -> Path:
    return Path(__file__).resolve().parents[1]


def sun3d_mesh(work: Path, data: Path) -> tuple[Path, dict]:
    """The real mesh (fused once into work/sun3d/mesh.ply) and its sidecar."""
    out = work / "sun3d" / "mesh.ply"
    if not out.is_file():
        from mcloc_ros.tools.mesh_from_rgbd import main as fuse

        print("fusing:", SUN3D_FUSE.format(frames=data / "fragment-2-rgbd-frames",
                                           intr=data / "camera-intrinsics.txt", out=out), flush=True)
        fuse(data / "fragment-2-rgbd-frames", data / "camera-intrinsics.txt", out, voxel_m=0.01, exclude_every=5)
    return out, json.loads(Path(str(out) + ".json").read_text())


def sun3d_views(info: dict, n_poses: int, rng) -> tuple[np.ndarray, Camera, list[np.ndarray]]:
    """(P * 48, 4, 4) cam_from_world candidates, the 640x480 camera, and every frame's
    world_from_cam (for the map's room extent)."""
    from mcloc_ros.rgbd import list_frames, read_intrinsics

    frames = {f.name: f for f in list_frames(info["frames_dir"])}
    held = [frames[n].world_from_cam() for n in info["held_out_frames"]]
    held = [held[i] for i in np.linspace(0, len(held) - 1, min(n_poses, len(held))).round().astype(int)]
    K = read_intrinsics(info["intrinsics"])
    up = info.get("up_axis", "y")
    cands = np.concatenate([perturb_poses(np.repeat(p[None], CANDIDATES, 0), rng, 0.15, 0.05, 5.0, up) for p in held])
    return invert_pose(cands), Camera.from_K(K, 640, 480), [f.world_from_cam() for f in frames.values()]


def synthetic(kind: str, work: Path, n_poses: int, rng) -> tuple[Path, np.ndarray, Camera]:
    from mcloc_ros.queries import load_queries
    from mcloc_ros.scenes import make_scene

    d = work / kind
    if not (d / "queries.json").is_file():
        make_scene(kind, d, n_queries=max(n_poses, 4), seed=0, width=640, height=480, progress=False)
    qs = load_queries(d / "queries.json")[:n_poses]
    cands = np.concatenate([perturb_poses(np.repeat(q.gt_world_from_cam[None], CANDIDATES, 0), rng, 0.15, 0.05,
                                          5.0, "z") for q in qs])
    return d / "mesh.glb", invert_pose(cands), qs[0].camera


def tiled_map(mesh_path: Path, camera_poses: list[np.ndarray], up: str, work: Path) -> Path:
    """The mesh repeated on a 3x3 grid in the horizontal plane; cell = the mesh's and the
    cameras' bounds plus 0.5 m, so that the centre copy's cameras stay in their own room."""
    out = work / "map3x3" / "map.ply"
    if out.is_file():
        return out
    m = trimesh.load(str(mesh_path), process=False)
    eyes = np.stack([T[:3, 3] for T in camera_poses])
    step = np.maximum(m.bounds[1], eyes.max(0)) - np.minimum(m.bounds[0], eyes.min(0)) + 0.5
    axis = "xyz".index(up.strip("-"))
    a, b = [i for i in range(3) if i != axis]
    offsets = []
    for i in (-1, 0, 1):
        for j in (-1, 0, 1):
            o = np.zeros(3)
            o[a], o[b] = i * step[a], j * step[b]
            offsets.append(o)
    nv = len(m.vertices)
    big = trimesh.Trimesh(np.concatenate([m.vertices + o for o in offsets]),
                          np.concatenate([m.faces + k * nv for k in range(len(offsets))]),
                          vertex_colors=np.tile(m.visual.vertex_colors, (len(offsets), 1)), process=False)
    out.parent.mkdir(parents=True, exist_ok=True)
    big.export(out)
    return out


def _row_key(cam: Camera, budget: float | None) -> str:
    """A row's name: the image size and the detail budget (None: the distance rule)."""
    return f"{cam.width}x{cam.height}" + (f" at {budget:g} triangles/px" if budget else " distance rule")


def time_backends(renderers: dict, views: np.ndarray, cam: Camera, rounds: int, desc: str,
                  budget: float | None = None) -> dict:
    """Median seconds per view of each renderer over rounds x poses (batches of 48),
    interleaved; the renderers are warmed up on the first batch first. ``budget``: the detail
    budget (triangles per pixel) every render is drawn at, as the presets' stages draw."""
    batches = [views[i:i + CANDIDATES] for i in range(0, len(views), CANDIDATES)]
    for r in renderers.values():
        r.render(batches[0], cam, max_triangles_per_px=budget)
    times: dict[str, list[float]] = {k: [] for k in renderers}
    tris: dict[str, list[int]] = {k: [] for k in renderers}
    for _ in tqdm(range(rounds), desc=desc, unit="round", leave=False):
        for b in batches:
            for k, r in renderers.items():
                t0 = time.perf_counter()
                r.render(b, cam, max_triangles_per_px=budget)
                times[k].append((time.perf_counter() - t0) / len(b))
                tris[k].append(getattr(r, "last_stats", {}).get("triangles", 0) / len(b))
    return {k: {"ms_per_view": 1e3 * float(np.median(v)), "triangles_per_view": float(np.median(tris[k]))}
            for k, v in times.items()}


def agreement(ref: Renderer, other: Renderer, views: np.ndarray, cam: Camera, budget: float | None = None) -> dict:
    sys.path.insert(0, str(_repo() / "test"))
    from render_fixtures import agreement as agree
    from render_fixtures import edges

    a = ref.render(views, cam, depth=True, max_triangles_per_px=budget)  # pyrender: full detail anyway
    b = other.render(views, cam, max_triangles_per_px=budget)
    colour, mask = agree(a, b, edges(a.depth, a.mask))
    diff = np.abs(a.rgb.astype(int) - b.rgb.astype(int)).max(-1)
    return {"within8_no_edges": colour, "mask_no_edges": mask, "within8_all": float((diff <= 8).mean()),
            "mask_all": float((a.mask == b.mask).mean())}


def visibility(renderer, views: np.ndarray, cam: Camera, budget: float | None) -> dict:
    """Per view: the chunks whose boxes meet the frustum, the chunks its pixels show (chunk ids
    at the distance rule's detail), and the median triangles the renderer's budget rule draws
    over each set (its draw planner, render.plan.DrawPlanner)."""
    planner = renderer.planner
    eyes = invert_pose(views)[:, :3, 3]
    in_frustum = planner.visible(views, cam, renderer.znear, renderer.zfar)
    shown = np.zeros_like(in_frustum)
    for n, row in enumerate(renderer.chunk_ids(views, cam).reshape(len(views), -1)):  # batched inside
        shown[n, np.unique(row[row >= 0])] = True
    out = {}
    for name, sel in (("frustum", in_frustum), ("shown", shown & in_frustum)):
        level = planner.levels_for(eyes, cam, sel, budget)
        drawn = planner.triangles_drawn(level, sel)
        out[name] = {"chunks_per_view": float(sel.sum(1).mean()), "triangles_per_view": float(np.median(drawn))}
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--work", type=Path, default=_repo() / "runs" / "bench_render")
    p.add_argument("--sun3d-dir", type=Path, default=_repo().parent / "shared" / "data" / "sun3d_studyroom")
    p.add_argument("--poses", type=int, default=4, help="true poses per scene (48 candidates each)")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--sides", type=int, nargs="+", default=[120, 240], help="short sides (px): 160x120, 320x240")
    p.add_argument("--scenes", nargs="+", default=["sun3d", "street", "room"])
    p.add_argument("--triangles-per-px", type=float, nargs="+", default=[0.0, 1.0],
                   help="detail budgets to measure at (0: the distance rule, no budget; the presets draw at 1)")
    p.add_argument("--skip-map", action="store_true")
    p.add_argument("--map-pyrender", action="store_true", help="also time pyrender on the 3x3 map (slow)")
    p.add_argument("--visibility", action="store_true",
                   help="the map case: what drawing only the chunks a view shows would draw (chunk-id pass)")
    p.add_argument("--renderer-option", action="append", default=[], metavar="KEY=JSON",
                   help="batched renderer option, e.g. budget_rule='\"density\"' or chunk_halo=true (repeatable)")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()
    opts = {k: json.loads(v) for k, v in (kv.split("=", 1) for kv in args.renderer_option)}
    rng = np.random.default_rng(0)
    args.work.mkdir(parents=True, exist_ok=True)
    cache = args.work / "lod_cache"
    print(f"{platform.node()} {platform.machine()}, {os.cpu_count()} cpus, load {os.getloadavg()[0]:.1f}; "
          f"{CANDIDATES} candidates around each of {args.poses} poses, {args.rounds} rounds", flush=True)
    report: dict = {"scenes": {}, "map": {}, "renderer_options": opts}
    # (short side, detail budget or None for the distance rule) of every measurement
    runs = [(side, budget or None) for side in args.sides for budget in args.triangles_per_px]
    for scene in args.scenes:
        if scene == "sun3d":
            mesh, info = sun3d_mesh(args.work, args.sun3d_dir)
            views, cam0, all_poses = sun3d_views(info, args.poses, rng)
        else:
            mesh, views, cam0 = synthetic(scene, args.work, args.poses, rng)
        t0 = time.perf_counter()
        batched = Renderer(mesh, lod_cache_dir=cache, **opts)
        build_s = time.perf_counter() - t0
        ref = Renderer(mesh, backend="pyrender")
        inf = batched.info()
        print(f"\n== {scene}: {mesh} ({batched.triangle_count} triangles; batched: {inf['chunks']} chunks of "
              f"{inf['chunk_cell_m']} m, levels {inf['level_triangles']}, built in {build_s:.1f} s)", flush=True)
        rows = {}
        for side, budget in runs:
            cam = cam0.with_short_side(side)
            t = time_backends({"pyrender": ref, "batched": batched}, views, cam, args.rounds, f"{scene} {side}", budget)
            ag = agreement(ref, batched, views[:: CANDIDATES // 4], cam, budget)
            ratio = t["batched"]["ms_per_view"] / t["pyrender"]["ms_per_view"]
            rows[_row_key(cam, budget)] = {**t, "ratio": ratio, "agreement": ag, "triangles_per_px": budget or 0.0}
            print(f"{_row_key(cam, budget)}: pyrender {t['pyrender']['ms_per_view']:7.2f} ms/view, batched "
                  f"{t['batched']['ms_per_view']:6.2f} ms/view ({t['batched']['triangles_per_view']:.0f} triangles "
                  f"drawn per view) -> ratio {ratio:.3f}; agreement {ag['within8_no_edges']:.3f} of pixels within "
                  f"8 levels ({ag['within8_all']:.3f} with edges), masks {ag['mask_no_edges']:.4f}", flush=True)
        report["scenes"][scene] = {"mesh": str(mesh), "triangles": batched.triangle_count, "build_s": build_s,
                                   "info": inf, "sizes": rows}
        batched.close()
        ref.close()

        if scene == "sun3d" and not args.skip_map:
            map_path = tiled_map(mesh, all_poses, info.get("up_axis", "y"), args.work)
            t0 = time.perf_counter()
            big = Renderer(map_path, lod_cache_dir=cache, **opts)
            build_s = time.perf_counter() - t0
            room = Renderer(mesh, lod_cache_dir=cache, **opts)
            rens = {"room": room, "map": big}
            if args.map_pyrender:
                rens["room pyrender"] = Renderer(mesh, backend="pyrender")
                rens["map pyrender"] = Renderer(map_path, backend="pyrender")
            times_room = big.triangle_count / room.triangle_count
            print(f"\n== map: {map_path} ({big.triangle_count} triangles = {times_room:.1f}"
                  f"x the room; {big.info()['chunks']} chunks; built in {build_s:.1f} s)", flush=True)
            for side, budget in runs:
                cam = cam0.with_short_side(side)
                t = time_backends(rens, views, cam, args.rounds, f"map {side}", budget)
                ratio = t["map"]["ms_per_view"] / t["room"]["ms_per_view"]
                tri_ratio = t["map"]["triangles_per_view"] / t["room"]["triangles_per_view"]
                # What the map costs in the picture: its renders against the room's alone, same views
                # and budget (the other rooms show through the fragment's open sides and holes).
                same = agreement(room, big, views[:: CANDIDATES // 4], cam, budget)
                report["map"][_row_key(cam, budget)] = {**t, "ratio": ratio, "triangle_ratio": tri_ratio,
                                                        "triangles_per_px": budget or 0.0, "map_vs_room": same}
                line = (f"{_row_key(cam, budget)}: room {t['room']['ms_per_view']:6.2f} ms/view, map "
                        f"{t['map']['ms_per_view']:6.2f} ms/view -> {ratio:.3f}x per candidate (triangles drawn "
                        f"{tri_ratio:.3f}x); map renders within 8 levels of the room's on "
                        f"{same['within8_no_edges']:.3f} of pixels, masks {same['mask_no_edges']:.4f}")
                if args.map_pyrender:
                    line += (f"; pyrender room {t['room pyrender']['ms_per_view']:.1f}, map "
                             f"{t['map pyrender']['ms_per_view']:.1f} ms/view")
                print(line, flush=True)
                if args.visibility:
                    vis = {k: visibility(rens[k], views, cam, budget) for k in ("room", "map")}
                    report["map"][_row_key(cam, budget)]["visibility"] = vis
                    for k, v in vis.items():
                        print(f"  {k}: {v['frustum']['chunks_per_view']:.0f} chunks in the frustum, "
                              f"{v['shown']['chunks_per_view']:.0f} shown; triangles drawn over those "
                              f"{v['frustum']['triangles_per_view']:.0f}, over the shown only "
                              f"{v['shown']['triangles_per_view']:.0f}", flush=True)
                    ideal = vis["map"]["shown"]["triangles_per_view"] / vis["room"]["shown"]["triangles_per_view"]
                    print(f"  map / room with only the shown chunks drawn (ideal occlusion culling): {ideal:.3f}x "
                          "triangles", flush=True)
            for r in rens.values():
                r.close()
    if args.json:
        args.json.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
