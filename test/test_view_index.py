"""The view index (mcloc_ros.view_index) on real meshes, the real renderer and the real backbone:
the free-space and coverage rules, the cache, retrieval of the index's own view, bad settings."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import trimesh

from mcloc_ros.geometry import invert_pose, pose_errors
from mcloc_ros.view_index import (IndexSettings, ViewIndexError, _free_positions, build_index, floor_height,
                                  load_or_build)

# A coarse index, so that a build takes seconds: 1 m grid, one height, 4 yaws, one pitch.
COARSE = IndexSettings(up_axis="z", step_m=1.0, height_step_m=1.0, band_m=(1.2, 1.5), n_yaw=4, pitches_deg=(-10.0,),
                       width=96, height=72, descriptors=("gem-mid", "mean-mid"))


@pytest.fixture(scope="module")
def room_mesh(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The synthetic room (6 x 5 x 2.8 m, vertex-coloured) as make-scene writes it."""
    from mcloc_ros.scenes import make_scene

    d = tmp_path_factory.mktemp("room")
    make_scene("room", d, n_queries=1, width=96, height=72)
    return d / "mesh_colour.ply"


@pytest.fixture(scope="module")
def extractor():
    from mcloc_ros.features import FeatureExtractor

    return FeatureExtractor()


@pytest.fixture(scope="module")
def room_index(room_mesh: Path, extractor, tmp_path_factory: pytest.TempPathFactory):
    cache = tmp_path_factory.mktemp("index-cache")
    return load_or_build(room_mesh, COARSE, cache_dir=cache, extractor=extractor, progress=False), cache


def _box_room(path: Path, ceiling: bool = True) -> Path:
    """A 6 x 6 x 3 m room facing inwards (its ceiling left out if not ``ceiling``) with a closed
    1 m crate on its floor, random vertex colours."""
    room = trimesh.creation.box(extents=(6, 6, 3)).subdivide().subdivide()
    room.apply_translation((0, 0, 1.5))
    room.invert()  # faces point into the room
    if not ceiling:
        room.update_faces(room.triangles_center[:, 2] < 2.99)
    crate = trimesh.creation.box(extents=(1, 1, 1)).subdivide()
    crate.apply_translation((1.5, 1.5, 0.5))
    mesh = trimesh.util.concatenate([room, crate])
    rng = np.random.default_rng(0)
    colours = rng.integers(0, 256, (len(mesh.vertices), 4), dtype=np.uint8)
    colours[:, 3] = 255
    mesh.visual.vertex_colors = colours
    mesh.export(path)
    return path


def test_free_space_rule_rejects_inside_and_near_surface(tmp_path: Path) -> None:
    from mcloc_ros.render import Renderer

    mesh = _box_room(tmp_path / "box_room.ply")
    s = IndexSettings(up_axis="z", clearance_m=0.2)
    P = np.array([[0.0, 0.0, 1.5],     # free, middle of the room
                  [1.5, 1.5, 0.5],     # inside the crate
                  [2.9, 0.0, 1.5],     # 0.1 m from a wall
                  [-1.0, 1.0, 1.2],    # free
                  [1.5, 1.5, 1.1]])    # 0.1 m above the crate
    with Renderer(str(mesh), cull_faces=True) as front, Renderer(str(mesh), cull_faces=False) as both:
        free, back = _free_positions(front, both, P, s)
    assert free.tolist() == [True, False, False, True, False]
    # from inside the crate every ray meets its back faces, but the bottom, which lies on the floor
    assert back[1] >= 5 / 6 - 0.01 and back[0] == 0.0


def test_views_keep_clearance_band_and_coverage(room_index, room_mesh: Path) -> None:
    from mcloc_ros.render import Renderer

    index, _ = room_index
    tm = trimesh.load(str(room_mesh), force="mesh")
    centres = index.poses[:, :3, 3]
    assert len(index) > 20 and index.info["free_positions"] < index.info["grid_positions"]
    # distance to 300k points spread over the surface (~2.5 cm apart; independent of the
    # cube-map test that chose the positions)
    from scipy.spatial import cKDTree

    points, _ = trimesh.sample.sample_surface(tm, 300_000, seed=0)
    dist, _ = cKDTree(points).query(centres)
    assert dist.min() >= COARSE.clearance_m - 0.03
    floor = floor_height(np.asarray(tm.vertices), np.asarray(tm.faces), np.array([0.0, 0.0, 1.0]))
    assert abs(floor - tm.bounds[0, 2]) < 0.05
    assert np.all((centres[:, 2] >= floor + 1.2 - 1e-6) & (centres[:, 2] <= floor + 1.5 + 1e-6))
    reach = np.array([COARSE.margin_m, COARSE.margin_m, 0.0])  # the grid's margin, across up only
    assert np.all((centres >= tm.bounds[0] - reach) & (centres <= tm.bounds[1] + reach))
    assert index.coverage.min() >= COARSE.min_coverage
    with Renderer(str(room_mesh), cull_faces=True) as r:
        out = r.render(invert_pose(index.poses[:5]), COARSE.view_camera, max_triangles_per_px=COARSE.detail)
    np.testing.assert_allclose(out.mask.reshape(5, -1).mean(1), index.coverage[:5], atol=1e-6)
    for d in index.descriptors.values():
        assert d.shape[0] == len(index)
        np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-5)


def test_min_coverage_drops_views(tmp_path: Path, extractor) -> None:
    mesh = _box_room(tmp_path / "open_room.ply", ceiling=False)  # views looking up see the sky
    s = replace(COARSE, step_m=2.0, pitches_deg=(-10.0, 40.0), descriptors=("gem-mid",))
    loose = build_index(mesh, replace(s, min_coverage=0.0), extractor=extractor, progress=False)
    strict = build_index(mesh, replace(s, min_coverage=0.9), extractor=extractor, progress=False)
    assert len(strict) < len(loose)
    assert loose.coverage.min() < 0.9 <= strict.coverage.min()


def test_cache_reused_and_invalidated(room_index, room_mesh: Path, extractor) -> None:
    index, cache = room_index
    again = load_or_build(room_mesh, COARSE, cache_dir=cache, extractor=extractor, progress=False)
    assert again.info["loaded"] and not index.info["loaded"]
    assert again.info["path"] == index.info["path"] and Path(again.info["path"]).parent == cache
    np.testing.assert_array_equal(again.poses, index.poses)
    for name, d in index.descriptors.items():
        np.testing.assert_array_equal(again.descriptors[name], d)
    changed = load_or_build(room_mesh, replace(COARSE, n_yaw=3), cache_dir=cache, extractor=extractor, progress=False)
    assert not changed.info["loaded"] and changed.info["path"] != index.info["path"]
    assert changed.info["orientations"] == 3
    assert len(list(cache.glob("*.npz"))) == 2


def test_render_at_an_index_pose_retrieves_it(room_index, room_mesh: Path, extractor) -> None:
    from mcloc_ros.render import Renderer

    index, _ = room_index
    rows = np.linspace(0, len(index) - 1, 6).astype(int)
    photo_cam = COARSE.view_camera.scaled(320, 240)  # a bigger photo, resampled by describe()
    with Renderer(str(room_mesh)) as r:
        photos = r.render(invert_pose(index.poses[rows]), photo_cam).rgb
    for name in index.descriptors:
        top, scores = index.rank(index.describe(photos, photo_cam, extractor, name), name, 5)
        assert np.all(scores[:, 0] >= scores[:, -1])
        for i, row in enumerate(rows):
            t, a = pose_errors(index.poses[top[i]], np.broadcast_to(index.poses[row], (5, 4, 4)))
            assert np.any((t <= 0.5) & (a <= 30.0)), (name, row, top[i])


@pytest.mark.parametrize("bad, word", [({"step_m": 0.0}, "step_m 0.0"), ({"step_m": -0.3}, "step_m -0.3"),
                                       ({"band_m": (2.0, 1.0)}, "band_m (2.0, 1.0)"),
                                       ({"height_step_m": 0.0}, "height_step_m 0.0"),
                                       ({"n_yaw": 0}, "n_yaw 0"), ({"descriptors": ("gem-deep",)}, "gem-deep"),
                                       ({"margin_m": -1.0}, "margin_m -1.0"),
                                       ({"up_axis": "w"}, "'w'")])
def test_bad_settings_raise_naming_the_value(bad: dict, word: str) -> None:
    with pytest.raises(ValueError, match=word.replace("(", r"\(").replace(")", r"\)")):
        IndexSettings(**bad)


def test_band_above_the_mesh_is_empty_of_views(room_mesh: Path, extractor, tmp_path: Path) -> None:
    with pytest.raises(ViewIndexError, match="no view"):
        build_index(room_mesh, replace(COARSE, band_m=(10.0, 10.5)), extractor=extractor, progress=False)
    with pytest.raises(ViewIndexError, match="no such file"):
        load_or_build(tmp_path / "missing.ply", COARSE, cache_dir=tmp_path)


def test_make_index_command_builds_then_loads(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from mcloc_ros.cli import main

    mesh = _box_room(tmp_path / "box_room.ply")
    argv = ["make-index", "--mesh", str(mesh), "--up-axis", "z", "--step-m", "2", "--n-yaw", "2", "--pitches-deg",
            "-10", "--width", "64", "--height", "48", "--band-m", "1.2,1.3", "--cache-dir", str(tmp_path / "c"),
            "--no-progress"]
    assert main(argv) == 0
    first = capsys.readouterr().out
    assert main(argv) == 0
    second = capsys.readouterr().out
    assert "built in" in first and "loaded in" in second and " views (" in second
    assert main(argv[:3] + ["--step-m", "0"]) == 2
    assert "step_m 0.0" in capsys.readouterr().out


def test_retrieve_gives_distinct_hypotheses_best_first(room_index, room_mesh: Path, extractor) -> None:
    from mcloc_ros.render import Renderer

    index, _ = room_index
    row = len(index) // 3
    with Renderer(str(room_mesh)) as r:
        photo = r.render(invert_pose(index.poses[row][None]), COARSE.view_camera).rgb[0]
    hyps = index.retrieve(photo, COARSE.view_camera, extractor, k=4, descriptor="gem-mid", min_separation_m=1.5,
                          min_separation_deg=60.0)
    assert len(hyps) == 4 and [h.score for h in hyps] == sorted((h.score for h in hyps), reverse=True)
    t, a = pose_errors(hyps[0].world_from_cam[None], index.poses[row][None])
    assert t[0] <= 0.5 and a[0] <= 30.0
    for i in range(4):
        for j in range(i):
            t, a = pose_errors(hyps[i].world_from_cam[None], hyps[j].world_from_cam[None])
            assert t[0] >= 1.5 or a[0] >= 60.0
    with pytest.raises(ViewIndexError, match="k 0"):
        index.retrieve(photo, COARSE.view_camera, extractor, k=0, descriptor="gem-mid")
    with pytest.raises(ViewIndexError, match="gem-coarse"):  # the default descriptor, not in this index
        index.retrieve(photo, COARSE.view_camera, extractor)
