"""Synthetic scenes: determinism, size, variants, camera poses, domain shift and make_scene
on the real renderer."""
from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from mcloc_ros.geometry import camera_centers, invert_pose, pose_errors
from mcloc_ros.queries import load_image, load_queries
from mcloc_ros.render import Renderer, load_mesh
from mcloc_ros.scenes import (build_scene, colour_only, default_camera, domain_shift, is_free, make_scene,
                              raw_geometry, sample_camera_poses)

CAM = default_camera(160, 120)


def _geom(scene: trimesh.Scene) -> trimesh.Trimesh:
    (g,) = scene.geometry.values()
    return g


@pytest.fixture(scope="module")
def street():
    return build_scene("street", 3)


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    out = tmp_path_factory.mktemp("street_scene")
    qpath = make_scene("street", out, n_queries=4, seed=5, width=160, height=120, init_trans_m=1.2, init_rot_deg=7.0)
    return out, qpath


def test_build_is_deterministic_per_seed(street):
    again = build_scene("street", 3)
    a, b = _geom(street), _geom(again)
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.visual.uv, b.visual.uv)
    np.testing.assert_array_equal(np.asarray(a.visual.material.baseColorTexture),
                                  np.asarray(b.visual.material.baseColorTexture))
    other = _geom(build_scene("street", 4))
    assert a.vertices.shape != other.vertices.shape or not np.allclose(a.vertices, other.vertices)


@pytest.mark.parametrize("kind, max_faces", [("street", 4000), ("room", 2000)])
def test_scenes_are_small_single_atlas_meshes(kind, max_faces):
    scene = build_scene(kind, 0)
    g = _geom(scene)
    assert 100 < len(g.faces) <= max_faces
    tex = np.asarray(g.visual.material.baseColorTexture)
    assert tex.shape[1] == 2048 and tex.shape[0] <= 2048
    lo, hi = scene.bounds
    if kind == "street":
        assert hi[0] - lo[0] >= 60 and hi[2] - lo[2] > 6  # a long street, z up, buildings
    else:
        np.testing.assert_allclose(hi - lo, [6.0, 5.0, 2.8], atol=1e-6)
    assert scene.metadata["mcloc"]["kind"] == kind and scene.metadata["mcloc"]["solids"]


def test_textures_have_multiscale_structure(street):
    """Texture energy at 1/4 .. 1/16 resolution, not only pixel noise."""
    tex = np.asarray(_geom(street).visual.material.baseColorTexture).astype(float).mean(-1)
    for f in (4, 8, 16):
        h, w = tex.shape[0] // f * f, tex.shape[1] // f * f
        small = tex[:h, :w].reshape(h // f, f, w // f, f).mean((1, 3))
        gx = np.abs(np.diff(small, axis=1)).mean()
        assert gx > 3.0, f"little structure at 1/{f}"


@pytest.mark.parametrize("kind", ["street", "room"])
def test_camera_poses_are_plausible(kind):
    scene = build_scene(kind, 1)
    poses = sample_camera_poses(kind, 12, np.random.default_rng(0))
    assert poses.shape == (12, 4, 4)
    np.testing.assert_allclose(poses[:, :3, :3] @ np.swapaxes(poses[:, :3, :3], 1, 2), np.tile(np.eye(3), (12, 1, 1)),
                               atol=1e-9)
    c = camera_centers(poses)
    assert np.all((c[:, 2] >= 1.2) & (c[:, 2] <= 1.8))
    assert all(is_free(scene, ci) for ci in c)
    fwd = poses[:, :3, 2]
    assert np.all(np.abs(fwd[:, 2]) < np.sin(np.deg2rad(25)))  # slight pitch only
    if kind == "street":
        assert np.mean(np.abs(fwd[:, 0]) > np.cos(np.deg2rad(55))) > 0.9  # mostly along the street (x)
    with Renderer(scene) as r:
        out = r.render(invert_pose(poses), CAM, depth=True)
    centre_depth = out.depth[:, 50:70, 70:90]
    assert np.all(np.median(centre_depth.reshape(12, -1), axis=1) > 1.0)  # not staring into a wall
    assert np.all(out.rgb.reshape(12, -1).std(axis=1) > 15)  # something to see


def test_colour_and_raw_variants_render(street):
    poses = invert_pose(sample_camera_poses("street", 3, np.random.default_rng(2)))
    colour, raw = colour_only(street, target_faces=20000), raw_geometry(street)
    assert 10000 < len(_geom(colour).faces) < 40000 and _geom(colour).visual.kind == "vertex"
    assert len(_geom(raw).faces) == len(_geom(street).faces) and not _geom(raw).visual.defined
    with Renderer(street) as r:
        tex = r.render(poses, CAM)
    with Renderer(colour) as r:
        assert r.shading == "flat"
        col = r.render(poses, CAM)
    with Renderer(raw) as r:
        assert r.shading == "lit"
        lit = r.render(poses, CAM)
    # Same geometry: the same pixels are hit (up to anti-aliased edges).
    for out in (col, lit):
        assert np.mean(out.mask == tex.mask) > 0.99
    # The colour mesh shows the texture's colours at low frequency.
    blur = lambda im: im.reshape(3, 12, 10, 16, 10, 3).mean((2, 4))  # noqa: E731
    err = np.abs(blur(col.rgb.astype(float)) - blur(tex.rgb.astype(float))).mean()
    assert err < 25
    hit = lit.mask
    grey = lit.rgb[hit].astype(int)
    assert np.abs(grey[:, 0] - grey[:, 2]).max() <= 2 and grey.mean() > 40


def test_domain_shift_is_camera_like_and_seeded():
    rgb = np.asarray(np.random.default_rng(0).integers(0, 256, (60, 80, 3)), np.uint8)
    a = domain_shift(rgb, np.random.default_rng(1))
    b = domain_shift(rgb, np.random.default_rng(1))
    np.testing.assert_array_equal(a, b)
    assert a.shape == rgb.shape and a.dtype == np.uint8
    assert np.abs(a.astype(int) - rgb).mean() > 3
    none = domain_shift(rgb, np.random.default_rng(1), strength=0.0)
    assert np.abs(none.astype(int) - rgb).max() <= 1
    batch = domain_shift(np.stack([rgb, rgb]), np.random.default_rng(1))
    assert batch.shape == (2, 60, 80, 3)
    with pytest.raises(ValueError, match="uint8"):
        domain_shift(rgb.astype(float), np.random.default_rng(1))


def test_make_scene_writes_files_and_queries(made):
    out, qpath = made
    for name in ("mesh.glb", "mesh_colour.ply", "mesh_raw.ply", "queries.json", "scene.json"):
        assert (out / name).is_file(), name
    meta = json.loads((out / "scene.json").read_text())
    assert meta["kind"] == "street" and meta["seed"] == 5 and meta["up"] == "z"
    assert meta["triangles"]["textured"] == meta["triangles"]["raw"] > 100
    queries = load_queries(qpath)
    assert len(queries) == 4
    init = np.stack([q.world_from_cam for q in queries])
    gt = np.stack([q.gt_world_from_cam for q in queries])
    dt, dr = pose_errors(init, gt)
    np.testing.assert_allclose(dt, 1.2, atol=1e-6)
    np.testing.assert_allclose(dr, 7.0, atol=1e-4)
    scene = build_scene("street", 5)
    assert all(is_free(scene, c, 0.0) for c in camera_centers(init))
    images = [load_image(q.image, q.camera) for q in queries]
    assert all(im.shape == (120, 160, 3) for im in images)
    assert [q.extra["name"] for q in queries] == [f"street_{i:03d}" for i in range(4)]
    with Renderer(out / "mesh.glb") as r:
        at_gt = r.render(invert_pose(gt), queries[0].camera).rgb
        at_init = r.render(invert_pose(init), queries[0].camera).rgb
    for i, im in enumerate(images):
        # Similar (structure), but not identical (exposure, colour, blur, noise).
        corr_gt = np.corrcoef(im.ravel().astype(float), at_gt[i].ravel())[0, 1]
        corr_init = np.corrcoef(im.ravel().astype(float), at_init[i].ravel())[0, 1]
        assert corr_gt > 0.85 and corr_gt > corr_init + 0.1
        assert np.abs(im.astype(float) - at_gt[i]).mean() > 1.0


def test_glb_round_trip_renders_like_the_scene(made):
    out, qpath = made
    gt = np.stack([q.gt_world_from_cam for q in load_queries(qpath)])
    with Renderer(build_scene("street", 5)) as r:
        mem = r.render(invert_pose(gt), CAM, depth=True)
    with Renderer(load_mesh(out / "mesh.glb")) as r:
        disk = r.render(invert_pose(gt), CAM, depth=True)
    assert np.abs(mem.rgb.astype(int) - disk.rgb).mean() < 1.0
    np.testing.assert_allclose(mem.depth, disk.depth, atol=1e-3)
    with Renderer(out / "mesh_colour.ply") as r:
        assert r.shading == "flat" and r.render(invert_pose(gt[:1]), CAM).rgb.mean() > 20
    with Renderer(out / "mesh_raw.ply") as r:
        assert r.shading == "lit"


def test_make_scene_refuses_to_overwrite_and_validates(made, tmp_path):
    out, _ = made
    with pytest.raises(FileExistsError, match="overwrite"):
        make_scene("street", out, n_queries=1)
    with pytest.raises(ValueError, match="'castle'"):
        make_scene("castle", tmp_path / "x")
    with pytest.raises(ValueError, match="'shiny'"):
        make_scene("room", tmp_path / "x", query_appearance="shiny")


def test_room_scene_with_raw_queries(tmp_path):
    qpath = make_scene("room", tmp_path, n_queries=2, seed=1, width=160, height=120, init_trans_m=0.3,
                       init_rot_deg=5.0, query_appearance="raw")
    queries = load_queries(qpath)
    im = load_image(queries[0].image, queries[0].camera)
    assert np.abs(im[..., 0].astype(int) - im[..., 2]).mean() < 12  # grey renders (a small colour cast)
    dt, dr = pose_errors(np.stack([q.world_from_cam for q in queries]), np.stack([q.gt_world_from_cam for q in queries]))
    np.testing.assert_allclose(dt, 0.3, atol=1e-6)
    np.testing.assert_allclose(dr, 5.0, atol=1e-4)
