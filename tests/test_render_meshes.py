"""Decimated render meshes: the geometry they keep, the model they leave alone, the images
they draw (``--perception decimate:mm=X``)."""

from __future__ import annotations

import numpy as np
import pytest

from comani.sim.render_meshes import closest_on_triangles, deviation, simplify_within, weld
from comani.tasks import suite_tasks


def test_closest_points_on_triangles_are_never_beaten_by_a_dense_sample():
    rng = np.random.default_rng(0)
    triangles = rng.normal(size=(100, 3, 3))
    points = 2 * rng.normal(size=(100, 3))
    closest = closest_on_triangles(points, triangles)
    u, v = np.meshgrid(np.linspace(0, 1, 101), np.linspace(0, 1, 101))
    inside = (u + v) <= 1
    u, v = u[inside], v[inside]
    for point, triangle, found in zip(points, triangles, closest, strict=True):
        a, b, c = triangle
        sample = a + u[:, None] * (b - a) + v[:, None] * (c - a)
        best = np.linalg.norm(sample - point, axis=1).min()
        found_distance = np.linalg.norm(found - point)
        assert found_distance <= best + 1e-9
        assert found_distance >= best - 0.02  # the sample's spacing bounds the gap


def _sphere(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    """A unit icosphere with its vertices split per face (as texture seams split them)."""
    t = (1 + 5 ** 0.5) / 2
    verts = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
                      [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]],
                     dtype=float)
    faces = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9],
                      [5, 11, 4], [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2],
                      [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10],
                      [8, 6, 7], [9, 8, 1]])
    tris = verts[faces]
    for _ in range(subdivisions):
        a, b, c = tris[:, 0], tris[:, 1], tris[:, 2]
        ab, bc, ca = (a + b) / 2, (b + c) / 2, (c + a) / 2
        tris = np.concatenate([np.stack(f, axis=1) for f in
                               ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))])
    tris = tris / np.linalg.norm(tris, axis=-1, keepdims=True)
    return tris.reshape(-1, 3).astype(np.float32), np.arange(len(tris) * 3).reshape(-1, 3)


def test_a_fine_sphere_is_decimated_within_the_tolerance_and_no_further():
    verts, faces = _sphere(5)  # 20,480 faces, radius 1 m
    welded_verts, welded_faces = weld(verts, faces)
    assert len(welded_verts) < len(verts) / 5 and len(welded_faces) == len(faces)
    coarse_verts, coarse_faces = simplify_within(verts, faces, tolerance=0.005)
    assert len(coarse_faces) < len(faces) / 4
    assert deviation(coarse_verts, coarse_faces, welded_verts, welded_faces) <= 0.005
    # a tolerance no decimation meets keeps the (welded) mesh
    _, same_faces = simplify_within(verts, faces, tolerance=1e-9)
    assert len(same_faces) == len(faces)
    radii = np.linalg.norm(coarse_verts, axis=1)
    assert np.all(np.abs(radii - 1) < 0.02)  # still a unit sphere


def test_decimations_are_cached_on_disk_per_mesh_and_tolerance(tmp_path, monkeypatch):
    from comani.sim import render_meshes

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    verts, faces = _sphere(3)
    first = render_meshes._cached_simplification(verts, faces, 0.01)
    (stored,) = (tmp_path / "comani" / "render-meshes").glob("*.npz")
    monkeypatch.setattr(render_meshes, "simplify_within", None)  # a second decimation fails
    again = render_meshes._cached_simplification(verts, faces, 0.01)
    for a, b in zip(first, again, strict=True):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(TypeError):  # another tolerance is another entry
        render_meshes._cached_simplification(verts, faces, 0.02)
    assert stored.exists()


@pytest.fixture(scope="module")
def env():
    from comani.sim.testing import shared_env

    return shared_env("mod")


@pytest.mark.sim
def test_decimated_meshes_draw_nearly_the_same_depth_and_labels(env):
    import mujoco

    from comani.sim.render_meshes import decimated_model

    env.reset(suite_tasks("mod")[0], 0)
    model = env.model
    render_model = decimated_model(model, 0.001)
    assert render_model.mesh_facenum.sum() < 0.6 * model.mesh_facenum.sum()
    colliding = {int(model.geom_dataid[g]) for g in range(model.ngeom)
                 if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH
                 and (model.geom_contype[g] or model.geom_conaffinity[g])}
    for mesh in colliding:  # collision meshes are never touched
        assert render_model.mesh_facenum[mesh] == model.mesh_facenum[mesh]
    for view in ("front", "wrist"):
        full = env.cameras.render(frozenset({"depth", "segmentation"}), camera=view)
        fast = env.cameras.render(frozenset({"depth", "segmentation"}), camera=view,
                                  mesh_tolerance=0.001)
        differ = full.segmentation != fast.segmentation
        assert differ.mean() < 0.002, f"{view}: {differ.sum()} pixels labelled otherwise"
        entity = (full.segmentation > 0) & ~differ & np.isfinite(full.depth)
        error = np.abs(full.depth - fast.depth)[entity]
        assert np.percentile(error, 99) < 0.002, view
        # RGB requests ignore the tolerance: the images a policy sees are unchanged
        np.testing.assert_array_equal(
            env.cameras.render(frozenset({"rgb"}), camera=view).rgb,
            env.cameras.render(frozenset({"rgb"}), camera=view, mesh_tolerance=0.001).rgb)


@pytest.mark.sim
def test_decimated_perception_gives_points_on_the_same_objects(env):
    from comani.sim.perception import Perception

    env.reset(suite_tasks("mod")[0], 0)
    keys = ("patient_points", "target_points")
    full, fast = Perception(), Perception(mesh_tolerance=0.001)
    observed = {}
    for name, perception in (("full", full), ("fast", fast)):
        env.set_perception(perception)
        perception.reset()
        perception.rng = np.random.default_rng(0)
        observed[name] = env.observe(keys)
    env.set_perception(Perception())
    for key in keys:
        centroid_gap = np.linalg.norm(observed["full"][key].mean(0) - observed["fast"][key].mean(0))
        assert centroid_gap < 0.01, key


@pytest.mark.sim
def test_the_perception_report_perceives_with_the_tolerance_it_reports(env, monkeypatch):
    from comani.sim.perception_report import build_report

    tolerances = []
    render = env.cameras.render

    def spy(images, *args, **kwargs):
        if "depth" in images:
            tolerances.append(kwargs.get("mesh_tolerance", 0.0))
        return render(images, *args, **kwargs)

    monkeypatch.setattr(env.cameras, "render", spy)
    report = build_report(env, suite_tasks("mod")[:1], scenes=1, settings=["front+wrist"],
                          reset_scenes=1, mesh_tolerance=0.001)
    assert report.to_dict()["mesh_tolerance_mm"] == pytest.approx(1.0)
    assert tolerances and set(tolerances) == {0.001}
