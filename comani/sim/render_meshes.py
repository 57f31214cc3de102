"""Decimated visual meshes for perception's depth and segmentation draws.

Software rendering (Mesa llvmpipe) spends its time on triangles, and the scene's visual meshes
hold ~250k of them for a 128x128 image (the bowl alone 42k, the robot's links 12-15k each). A
copy of the compiled model whose visual-only meshes keep far fewer faces draws nearly the same
depth and labels in a fraction of the time (docs/sim.md, "Speed"). Only the render context is
built from the copy: geom poses still come from the simulated model and data, so physics and
RGB images are untouched. Opt-in (``--perception decimate:mm=1``): it changes the points.
"""

from __future__ import annotations

import copy
import hashlib
import os

import mujoco
import numpy as np
from scipy.spatial import cKDTree

from comani.sim.assets import cache_dir

#: Meshes with at most this many faces are kept as they are.
SMALL_MESH_FACES = 500
#: The share of vertex deviations that must lie within the tolerance. Scanned meshes have thin
#: rims and slivers that any decimation moves by millimetres; a few such vertices change a
#: pixel or two at 128², which the render comparison in tests/test_render_meshes.py bounds.
DEVIATION_QUANTILE = 99.0
#: Candidate triangles per point when the deviation is measured (nearest by centroid).
_CANDIDATES = 16
#: Part of every cache key: bump it when the decimation itself changes.
CACHE_VERSION = 1


def decimated_model(model: mujoco.MjModel, tolerance: float) -> mujoco.MjModel:
    """A copy of ``model`` whose meshes used only by non-colliding geoms are decimated.

    Each such mesh keeps the smallest face count of 500, 1000, 2000, ... whose vertices lie
    within ``tolerance`` (metres) of the other surface, both ways, for
    :data:`DEVIATION_QUANTILE` percent of them. Meshes a colliding geom uses are never touched.
    Decimations are cached on disk (``~/.cache/comani/render-meshes``).
    """
    render = copy.copy(model)
    for mesh in _visual_only_meshes(model):
        verts, faces = _mesh(model, mesh)
        if len(faces) <= SMALL_MESH_FACES:
            continue
        new_verts, new_faces = _cached_simplification(verts, faces, tolerance)
        if len(new_faces) >= len(faces):
            continue
        vert_adr, face_adr = model.mesh_vertadr[mesh], model.mesh_faceadr[mesh]
        render.mesh_vert[vert_adr:vert_adr + len(new_verts)] = new_verts
        render.mesh_face[face_adr:face_adr + len(new_faces)] = new_faces
        render.mesh_vertnum[mesh] = len(new_verts)
        render.mesh_facenum[mesh] = len(new_faces)
        # depth and labels need no normals or texture: point every face at valid entries
        render.mesh_facenormal[face_adr:face_adr + len(new_faces)] = 0
        if model.mesh_texcoordnum[mesh]:
            render.mesh_facetexcoord[face_adr:face_adr + len(new_faces)] = 0
    return render


def _cached_simplification(verts: np.ndarray, faces: np.ndarray, tolerance: float
                           ) -> tuple[np.ndarray, np.ndarray]:
    digest = hashlib.sha1(verts.tobytes() + faces.tobytes()
                          + f"{tolerance:.6g}:{DEVIATION_QUANTILE:g}:{SMALL_MESH_FACES}:"
                          f"{CACHE_VERSION}".encode()).hexdigest()
    path = cache_dir("render-meshes") / f"{digest[:20]}.npz"
    if path.exists():
        with np.load(path) as stored:
            return stored["verts"], stored["faces"]
    new_verts, new_faces = simplify_within(verts, faces, tolerance)
    tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")
    np.savez(tmp, verts=new_verts, faces=new_faces)
    os.replace(tmp, path)  # atomic: parallel workers never read half a file
    return new_verts, new_faces


def simplify_within(verts: np.ndarray, faces: np.ndarray, tolerance: float
                    ) -> tuple[np.ndarray, np.ndarray]:
    """The coarsest decimation (500, 1000, 2000, ... faces) within ``tolerance`` of the mesh
    (see :func:`decimated_model`); the welded original when none is."""
    import fast_simplification

    verts, faces = weld(verts, faces)
    target = SMALL_MESH_FACES
    while target < len(faces):
        new_verts, new_faces = fast_simplification.simplify(
            verts, faces, target_count=target)
        if deviation(new_verts, new_faces, verts, faces) <= tolerance:
            return new_verts.astype(np.float32), new_faces.astype(np.int32)
        target *= 2
    return verts.astype(np.float32), faces.astype(np.int32)


def weld(verts: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge vertices at the same position (meshes split them at texture seams, which the
    simplifier would open into cracks) and drop the triangles that collapse."""
    unique, inverse = np.unique(np.round(verts.astype(np.float64), 7), axis=0,
                                return_inverse=True)
    welded = inverse.reshape(-1)[faces]
    keep = ((welded[:, 0] != welded[:, 1]) & (welded[:, 1] != welded[:, 2])
            & (welded[:, 0] != welded[:, 2]))
    return unique, welded[keep].astype(np.int64)


def deviation(verts_a: np.ndarray, faces_a: np.ndarray, verts_b: np.ndarray,
              faces_b: np.ndarray, quantile: float = DEVIATION_QUANTILE) -> float:
    """The ``quantile`` (percent) of the distances from either mesh's vertices to the other's
    surface (metres; 100 gives the largest)."""
    distances = np.concatenate([surface_distances(verts_a, verts_b, faces_b),
                                surface_distances(verts_b, verts_a, faces_a)])
    return float(np.percentile(distances, quantile))


def surface_distances(points: np.ndarray, verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Distance of each point to the mesh (its nearest of the triangles nearest by centroid)."""
    triangles = verts[faces]  # (F, 3, 3)
    k = min(_CANDIDATES, len(faces))
    _, nearest = cKDTree(triangles.mean(axis=1)).query(points, k=k)
    nearest = np.asarray(nearest).reshape(len(points), k)
    closest = closest_on_triangles(points[:, None, :], triangles[nearest])
    return np.linalg.norm(closest - points[:, None, :], axis=-1).min(axis=1)


def closest_on_triangles(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Closest point on each triangle ``tri[..., 3, 3]`` to ``p[..., 3]`` (Ericson, Real-Time
    Collision Detection 5.1.5), vectorised; degenerate triangles fall back to a vertex."""
    a, b, c = tri[..., 0, :], tri[..., 1, :], tri[..., 2, :]
    p = np.broadcast_to(p, a.shape)
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = _dot(ab, ap), _dot(ac, ap)
    bp, cp = p - b, p - c
    d3, d4 = _dot(ab, bp), _dot(ac, bp)
    d5, d6 = _dot(ab, cp), _dot(ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        v_in, w_in = vb / denom, vc / denom
        t_ab = d1 / (d1 - d3)
        t_ac = d2 / (d2 - d6)
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
    out = a + v_in[..., None] * ab + w_in[..., None] * ac
    regions = [  # later entries win: the reference's tests in reverse order
        ((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0), b + t_bc[..., None] * (c - b)),
        ((vb <= 0) & (d2 >= 0) & (d6 <= 0), a + t_ac[..., None] * ac),
        ((d6 >= 0) & (d5 <= d6), c),
        ((vc <= 0) & (d1 >= 0) & (d3 <= 0), a + t_ab[..., None] * ab),
        ((d3 >= 0) & (d4 <= d3), b),
        ((d1 <= 0) & (d2 <= 0), a),
    ]
    for mask, point in regions:
        out = np.where(mask[..., None], point, out)
    return np.where(np.isfinite(out), out, a)


def _dot(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.einsum("...i,...i->...", x, y)


def _visual_only_meshes(model: mujoco.MjModel) -> list[int]:
    mesh_geoms = model.geom_type == mujoco.mjtGeom.mjGEOM_MESH
    colliding = mesh_geoms & ((model.geom_contype != 0) | (model.geom_conaffinity != 0))
    used = set(model.geom_dataid[mesh_geoms].tolist())
    return sorted(used - set(model.geom_dataid[colliding].tolist()))


def _mesh(model: mujoco.MjModel, mesh: int) -> tuple[np.ndarray, np.ndarray]:
    vert_adr, vert_num = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
    face_adr, face_num = model.mesh_faceadr[mesh], model.mesh_facenum[mesh]
    return (model.mesh_vert[vert_adr:vert_adr + vert_num].copy(),
            model.mesh_face[face_adr:face_adr + face_num].copy())
