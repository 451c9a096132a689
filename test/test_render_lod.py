"""Level of detail and map chunks of the batched backend, on a TSDF mesh fused from real SUN3D
frames: decimation keeps the colours, levels are cached on disk by content and budget, a view
renders the same alone or in a batch, culling drops what no view sees without changing the
image, and a 3x3 map of rooms costs about what one room costs."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from mcloc_ros.geometry import invert_pose
from mcloc_ros.render import Renderer
from mcloc_ros.render.chunks import box_distances, boxes_in_frusta, frustum_planes, partition
from mcloc_ros.render.lod import build_levels, content_key, decimate
from mcloc_ros.render.meshdata import draw_groups
from render_fixtures import agreement, edges


@pytest.fixture(scope="module")
def group(sun3d):
    (g,) = draw_groups(trimesh.load_scene(str(sun3d["ply_colour"])), "flat")
    return g


def test_decimation_halves_the_triangles_and_keeps_the_colours(group):
    half = decimate(group, len(group.faces) // 2)
    assert abs(len(half.faces) - len(group.faces) // 2) < 0.02 * len(group.faces)
    assert half.colours.shape == (len(half.positions), 4) and half.faces.max() < len(half.positions)
    # Each new vertex has about the colour of the original surface nearest to it.
    from scipy.spatial import cKDTree

    _, near = cKDTree(group.positions).query(half.positions)
    err = np.abs(half.colours[:, :3].astype(int) - group.colours[near, :3]).mean()
    assert err < 12, err
    # Mean over vertices (not area-weighted, and decimation moves vertices): about the same.
    np.testing.assert_allclose(half.colours[:, :3].mean(0), group.colours[:, :3].mean(0), atol=6)


def test_levels_are_cached_on_disk_by_content_and_budget(group, tmp_path):
    levels = build_levels(group, min_triangles=10_000, cache_dir=tmp_path)
    n = [len(lv.faces) for lv in levels]
    assert n[0] == len(group.faces) and len(levels) >= 4
    assert all(b < 0.6 * a for a, b in zip(n, n[1:]))  # each level about half the one before
    key = content_key(group)
    files = sorted(tmp_path.glob("*.npz"))
    assert len(files) == len(levels) - 1 and all(f.name.startswith(key[:32]) for f in files)
    # A second build reads the files: a level replaced on disk comes back as it is on disk.
    target = len(group.faces) >> 1
    path = tmp_path / f"{key[:32]}_{target}.npz"
    np.savez(path, positions=levels[2].positions, faces=levels[2].faces, colours=levels[2].colours)
    again = build_levels(group, min_triangles=10_000, cache_dir=tmp_path)
    np.testing.assert_array_equal(again[1].faces, levels[2].faces)
    # A damaged file is rebuilt; other content has another key.
    path.write_bytes(b"not a numpy file")
    rebuilt = build_levels(group, min_triangles=10_000, cache_dir=tmp_path)
    np.testing.assert_array_equal(rebuilt[1].faces, levels[1].faces)
    moved = group.with_geometry(group.positions + np.float32(1.0), group.faces, group.colours)
    assert content_key(moved) != key
    # Small or textured geometry gets no levels.
    assert len(build_levels(group, min_triangles=10 * len(group.faces), cache_dir=tmp_path)) == 1


@pytest.mark.parametrize("halo", [False, True])
def test_partition_keeps_every_face_inside_its_chunk_box(group, halo):
    """Without the halo every face is in one chunk; with it, faces that cross a cell border are
    also in the chunks they reach into, and no face is lost."""
    levels = [build_levels(group, min_triangles=10_000, cache_dir=None)]
    bounds = np.stack([group.positions.min(0), group.positions.max(0)]).astype(float)
    out, chunks = partition(levels, bounds, 0.5, halo=halo)
    assert len(chunks) > 10
    for L, (before, after) in enumerate(zip(levels[0], out[0])):
        if halo:
            assert len(after.faces) > len(before.faces)
            np.testing.assert_array_equal(np.unique(after.faces, axis=0), np.unique(before.faces, axis=0))
        else:
            np.testing.assert_array_equal(np.sort(after.faces, axis=None), np.sort(before.faces, axis=None))
        off = chunks.offsets[0][L]
        assert off[0] == 0 and off[-1] == len(after.faces)
        for c in range(0, len(chunks), 7):
            f = after.faces[off[c]:off[c + 1]]
            assert len(np.unique(f, axis=0)) == len(f)  # a face at most once in a chunk
            v = after.positions[f].reshape(-1, 3)
            if len(v):
                assert np.all(v >= chunks.boxes[c, 0] - 1e-5) and np.all(v <= chunks.boxes[c, 1] + 1e-5)
    assert chunks.triangles[0].sum() == len(out[0][0].faces)
    assert (chunks.triangles[0].sum() > len(group.faces)) == halo


@pytest.mark.parametrize("samples", [0, 4])
def test_a_view_renders_the_same_alone_or_in_a_batch(sun3d, samples):
    """Level of detail and culling are chosen per view and every view has its own layer with
    the same viewport, so a candidate's render does not depend on the rest of its batch."""
    cam = sun3d["camera"].with_short_side(120)
    views = sun3d["views"]
    with Renderer(sun3d["ply_colour"], samples=samples) as r:
        batch = r.render(views, cam, depth=True)
        for i in (0, 3, len(views) - 1):
            alone = r.render(views[i], cam, depth=True)
            np.testing.assert_array_equal(alone.rgb[0], batch.rgb[i])
            np.testing.assert_array_equal(alone.mask[0], batch.mask[i])
            np.testing.assert_array_equal(alone.depth[0], batch.depth[i])
        # In reverse order and in another batch size: the same images.
        again = r.render(views[::-1][:5], cam)
        np.testing.assert_array_equal(again.rgb, batch.rgb[::-1][:5])


def test_level_of_detail_draws_fewer_triangles_and_looks_the_same(sun3d):
    cam = sun3d["camera"].with_short_side(120)
    views = sun3d["views"]
    with Renderer(sun3d["ply_colour"], lod=False) as r:
        full = r.render(views, cam, depth=True)
        full_tris = r.last_stats["triangles"]
    with Renderer(sun3d["ply_colour"], lod_triangles_per_pixel=1.0) as r:
        assert r.n_levels >= 4
        lod = r.render(views, cam)
        lod_tris = r.last_stats["triangles"]
    assert lod_tris < 0.6 * full_tris, (lod_tris, full_tris)
    colour, mask = agreement(full, lod, edges(full.depth, full.mask))
    assert colour >= 0.97 and mask >= 0.99, (colour, mask)


def test_a_detail_budget_bounds_the_triangles_a_view_draws(sun3d):
    cam = sun3d["camera"].with_short_side(120)
    views = sun3d["views"]
    px = cam.width * cam.height
    with Renderer(sun3d["ply_colour"]) as r:
        default = r.render(views, cam)
        default_tris = r.last_stats["triangles"] / len(views)
        # A budget above what any view sees changes nothing.
        loose = r.render(views, cam, max_triangles_per_px=1e6)
        np.testing.assert_array_equal(loose.rgb, default.rgb)
        drawn = {}
        for budget in (2.0, 0.5):
            out = r.render(views, cam, max_triangles_per_px=budget)
            drawn[budget] = r.last_stats["triangles"] / len(views)
            assert out.mask.mean() > 0.5 * default.mask.mean()
        coarsest = r.level_triangles[-1]
        assert drawn[0.5] <= max(0.5 * px, coarsest), (drawn, px, coarsest)
        assert drawn[0.5] < drawn[2.0] <= max(2.0 * px, coarsest) and drawn[2.0] < default_tris, (drawn, default_tris)
        with pytest.raises(ValueError, match="max_triangles_per_px -1"):
            r.render(views, cam, max_triangles_per_px=-1)
    # The reference renderer draws full detail whatever the budget.
    with Renderer(sun3d["ply_colour"], backend="pyrender") as ref:
        np.testing.assert_array_equal(ref.render(views[:2], cam, max_triangles_per_px=0.5).rgb,
                                      ref.render(views[:2], cam).rgb)


def test_frustum_culling_drops_unseen_chunks_without_changing_the_image(sun3d):
    cam = sun3d["camera"].with_short_side(120)
    views = sun3d["views"][:4]
    with Renderer(sun3d["ply_colour"], lod=False, chunk_size_m=1000.0) as r:
        whole = r.render(views, cam)
        assert r.info()["chunks"] == 1
        whole_tris = r.last_stats["triangles"]
    with Renderer(sun3d["ply_colour"], lod=False, chunk_size_m=0.25, min_chunk_triangles=100) as r:
        chunked = r.render(views, cam)
        assert r.info()["chunks"] > 20
        chunk_tris = r.last_stats["triangles"]
        seen = boxes_in_frusta(frustum_planes(views, cam, r.znear, r.zfar), r.chunks.boxes)
    assert 0 < seen.sum() < seen.size  # some chunks are outside some frusta
    assert chunk_tris < whole_tris
    # The same faces hit the pixels (draw order may flip exact depth ties only).
    assert np.mean(np.all(chunked.rgb == whole.rgb, axis=-1)) > 0.999
    np.testing.assert_array_equal(chunked.mask, whole.mask)


def test_chunk_ids_name_the_chunk_each_pixel_shows(sun3d):
    """The chunk-id pass draws what render draws: ids exactly on the render's mask, each pixel's
    surface point (from the render's depth) inside the box of the chunk it names, and only
    chunks whose boxes meet the view's frustum."""
    cam = sun3d["camera"].with_short_side(120)
    views = sun3d["views"][:6]
    with Renderer(sun3d["ply_colour"], chunk_size_m=0.25, min_chunk_triangles=100) as r:
        assert len(r.chunks) > 20
        for budget in (None, 0.5):
            out = r.render(views, cam, depth=True, max_triangles_per_px=budget)
            ids = r.chunk_ids(views, cam, max_triangles_per_px=budget)
            assert ids.shape == out.mask.shape and ids.dtype == np.int32
            np.testing.assert_array_equal(ids >= 0, out.mask)
            seen = boxes_in_frusta(frustum_planes(views, cam, r.znear, r.zfar), r.chunks.boxes)
            for n in range(len(views)):
                v, u = np.nonzero(out.mask[n])
                z = out.depth[n][v, u]
                pc = np.stack([(u - cam.cx) / cam.fx * z, (v - cam.cy) / cam.fy * z, z], axis=1)
                world = invert_pose(views[n])
                pw = pc @ world[:3, :3].T + world[:3, 3]
                box = r.chunks.boxes[ids[n][v, u]]
                assert np.all((pw >= box[:, 0] - 0.01) & (pw <= box[:, 1] + 0.01))  # depth is 32-bit float
                assert np.all(seen[n, np.unique(ids[n][v, u])])
            assert len(np.unique(ids[ids >= 0])) > 10
        with pytest.raises(ValueError, match="max_triangles_per_px 0"):
            r.chunk_ids(views, cam, max_triangles_per_px=0)


def _nine_rooms(sun3d) -> trimesh.Trimesh:
    """The fused room repeated on a 3x3 grid (rooms side by side, a gap between them), so that
    the views stay inside the centre room."""
    room = trimesh.load(str(sun3d["ply_colour"]), process=False)
    eyes = invert_pose(sun3d["views"])[:, :3, 3]
    lo = np.minimum(room.bounds[0], eyes.min(0))
    hi = np.maximum(room.bounds[1], eyes.max(0))
    step = hi - lo + 0.5
    assert sun3d["info"]["up_axis"] == "y"  # rooms side by side along x and z
    offsets = [np.array([i * step[0], 0.0, j * step[2]]) for i in (-1, 0, 1) for j in (-1, 0, 1)]
    nv = len(room.vertices)
    return trimesh.Trimesh(np.concatenate([room.vertices + o for o in offsets]),
                           np.concatenate([room.faces + k * nv for k in range(9)]),
                           vertex_colors=np.tile(room.visual.vertex_colors, (9, 1)), process=False)


@pytest.fixture(scope="module")
def nine_rooms(sun3d):
    return _nine_rooms(sun3d)


def test_map_of_nine_rooms_costs_about_one_room(sun3d, nine_rooms):
    """The views inside the centre room: what the views draw, not the map's size, sets the cost."""
    cam = sun3d["camera"].with_short_side(120)
    with Renderer(sun3d["ply_colour"]) as r:
        one = r.render(sun3d["views"], cam)
        one_tris = r.last_stats["triangles"]
        room_faces = r.triangle_count
    with Renderer(nine_rooms) as r:
        assert r.triangle_count == 9 * room_faces
        nine = r.render(sun3d["views"], cam)
        nine_tris = r.last_stats["triangles"]
    assert nine_tris < 1.5 * one_tris, (nine_tris / one_tris)
    # Inside the room the images agree except where the other rooms show through its holes.
    assert np.mean(nine.mask | ~one.mask) > 0.99  # the room is all there (its levels differ a little)
    close = np.abs(nine.rgb.astype(int) - one.rgb).max(axis=-1) <= 8  # the map's levels are its own
    assert np.mean(close[one.mask]) > 0.9


def test_the_density_budget_rule_holds_a_map_to_the_budget_and_keeps_near_chunks_finer(sun3d, nine_rooms):
    """The experimental budget rule "density" (levels to 1/512, the halo) at 1 triangle a pixel:
    the map's views draw at most the budget, about what the room alone draws, and each view's
    near chunks keep finer levels than its far ones (the default "floor" rule draws every chunk
    a view sees at one floor level at least, so that the other rooms make the room coarser)."""
    cam = sun3d["camera"].with_short_side(120)
    views = sun3d["views"]
    budget = 1.0 * cam.width * cam.height
    opts = {"budget_rule": "density", "lod_max_levels": 10, "chunk_halo": True}
    with Renderer(sun3d["ply_colour"], **opts) as r:
        one = r.render(views, cam, max_triangles_per_px=1.0)
        one_tris = r.last_stats["triangles"]
    with Renderer(nine_rooms, **opts) as r:
        nine = r.render(views, cam, max_triangles_per_px=1.0)
        nine_tris = r.last_stats["triangles"]
        eyes = invert_pose(views)[:, :3, 3]
        seen = boxes_in_frusta(frustum_planes(views, cam, r.znear, r.zfar), r.chunks.boxes)
        level = r.planner.levels_for(eyes, cam, seen, 1.0)
        near = box_distances(eyes, r.chunks.boxes) < 1.0
    assert nine_tris <= budget * len(views), (nine_tris / len(views), budget)
    assert nine_tris < 1.3 * one_tris, (nine_tris / one_tris)
    both = [i for i in range(len(views)) if (seen[i] & near[i]).any() and (seen[i] & ~near[i]).any()]
    assert len(both) >= len(views) // 2
    assert all(level[i][seen[i] & near[i]].mean() < level[i][seen[i] & ~near[i]].mean() for i in both)
    close = np.abs(nine.rgb.astype(int) - one.rgb).max(axis=-1) <= 8
    assert np.mean(close[one.mask & nine.mask]) > 0.85
    with pytest.raises(ValueError, match="budget_rule 'nearest'"):
        Renderer(sun3d["ply_colour"], budget_rule="nearest")
    with pytest.raises(ValueError, match="lod_max_levels 0"):
        Renderer(sun3d["ply_colour"], lod_max_levels=0)


def test_chunk_halo_closes_the_cracks_between_levels(sun3d):
    """Chunks drawn at different levels leave cracks where their faces, assigned by centroid,
    do not meet; with the halo each chunk also draws its neighbours' faces that reach into its
    cell. Against the full mesh's silhouette, mixed levels (the density rule at a tight budget)
    lose fewer pixels with the halo, and at one level everywhere the halo changes nothing."""
    cam = sun3d["camera"].with_short_side(120)
    views = sun3d["views"]
    with Renderer(sun3d["ply_colour"], lod=False) as r:
        full = r.render(views, cam)
    lost, uniform = {}, {}
    for halo in (False, True):
        with Renderer(sun3d["ply_colour"], budget_rule="density", chunk_halo=halo) as r:
            out = r.render(views, cam, max_triangles_per_px=0.5)
            lost[halo] = float(np.mean(full.mask & ~out.mask))
            r.planner.levels_for = (lambda eyes, camera, visible, budget=None, r=r:
                                    np.full((len(eyes), len(r.chunks)), 3))
            uniform[halo] = r.render(views, cam)
    assert lost[True] < 0.8 * lost[False], lost
    assert np.mean(np.all(uniform[True].rgb == uniform[False].rgb, axis=-1)) > 0.999
    np.testing.assert_array_equal(uniform[True].mask, uniform[False].mask)


def test_baked_levels_keep_the_full_meshs_colours_under_a_tight_budget(sun3d, tmp_path):
    """At a budget of 0.5 triangles a pixel the views draw the coarsest levels: with their own
    averaged vertex colours they lose the map's appearance, with the full mesh's colours baked
    into a texture (bake.py) they keep most of it. A second renderer reads the bake from the
    cache and draws the same images."""
    cam = sun3d["camera"].with_short_side(120)
    views = sun3d["views"]
    with Renderer(sun3d["ply_colour"], lod=False) as r:
        full = r.render(views, cam, depth=True)
    ref_edges = edges(full.depth, full.mask)
    out = {}
    for name, opts in (("averaged", {"lod_texture": False}), ("baked", {})):
        with Renderer(sun3d["ply_colour"], lod_cache_dir=tmp_path, **opts) as r:
            assert r.n_levels >= 4
            out[name] = r.render(views, cam, max_triangles_per_px=0.5)
            tris = r.last_stats["triangles"]
        assert tris <= max(0.5 * cam.width * cam.height, r.level_triangles[-1]) * len(views)
    assert any(p.name.split("_")[1] == "bake-v1" for p in tmp_path.iterdir())
    colour = {k: agreement(full, v, ref_edges) for k, v in out.items()}
    assert colour["baked"][0] >= 0.97 and colour["baked"][1] >= 0.99, colour
    assert colour["baked"][0] >= colour["averaged"][0] + 0.1, colour
    with Renderer(sun3d["ply_colour"], lod_cache_dir=tmp_path) as r:
        again = r.render(views, cam, max_triangles_per_px=0.5)
    np.testing.assert_array_equal(again.rgb, out["baked"].rgb)
