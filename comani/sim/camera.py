"""The cameras: pinhole model, extrinsics, and cheap headless renders.

Camera-frame points (``*_points`` observations) use the **OpenCV convention**: x to image-right,
y to image-down, z forward along the optical axis (depth > 0). ``cam_extrinsics`` is the
camera-to-world transform in that convention, ``cam_intrinsics`` the matching pinhole matrix
(pixel (u, v) has its centre at (u + 0.5, v + 0.5)). The default camera looks over the robot's
shoulder with image-right = world -y = the robot's right (docs/conventions.md).

Renders hide collision geoms (group 0) and all sites, so RGB, depth and segmentation show what a
real camera would see.
"""

from __future__ import annotations

import atexit
from dataclasses import dataclass
from typing import Protocol

import mujoco
import numpy as np

from comani.errors import CoManiValueError
from comani.sim.perception_spec import CAMERA_ALIASES
from comani.sim.robosuite_model import DEFAULT_CAMERA, MAX_RENDER_SIZE

#: MuJoCo camera axes (x right, y up, looking along -z) -> OpenCV axes (x right, y down, +z).
MUJOCO_TO_OPENCV = np.diag([1.0, -1.0, -1.0])


def visible_geoms_option() -> mujoco.MjvOption:
    """Scene option that shows visual geoms only: no collision boxes (group 0), no sites."""
    option = mujoco.MjvOption()
    option.geomgroup[:] = 1
    option.geomgroup[0] = 0
    option.sitegroup[:] = 0
    return option


@dataclass(frozen=True)
class CameraModel:
    """Pinhole intrinsics and camera-to-world extrinsics (OpenCV axes) for one image size."""

    intrinsics: np.ndarray  # (3, 3)
    extrinsics: np.ndarray  # (4, 4) camera -> world
    width: int
    height: int

    def world_to_camera(self, points: np.ndarray) -> np.ndarray:
        rot, trans = self.extrinsics[:3, :3], self.extrinsics[:3, 3]
        return (np.asarray(points) - trans) @ rot

    def camera_to_world(self, points: np.ndarray) -> np.ndarray:
        rot, trans = self.extrinsics[:3, :3], self.extrinsics[:3, 3]
        return np.asarray(points) @ rot.T + trans

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """(N, 3) camera-frame points -> (N, 2) continuous pixel coordinates (u, v)."""
        uvw = np.asarray(points_cam) @ self.intrinsics.T
        return uvw[:, :2] / uvw[:, 2:3]

    def back_project(self, depth: np.ndarray, pixels: np.ndarray | None = None) -> np.ndarray:
        """Depth image -> camera-frame points, for all pixels or the (N, 2) (row, col) given."""
        if pixels is None:
            rows, cols = np.indices(depth.shape)
            rows, cols = rows.reshape(-1), cols.reshape(-1)
        else:
            rows, cols = pixels[:, 0], pixels[:, 1]
        z = depth[rows, cols].astype(float)
        fx, fy = self.intrinsics[0, 0], self.intrinsics[1, 1]
        cx, cy = self.intrinsics[0, 2], self.intrinsics[1, 2]
        x = (cols + 0.5 - cx) / fx * z
        y = (rows + 0.5 - cy) / fy * z
        return np.stack([x, y, z], axis=1)


@dataclass
class RenderedFrame:
    """What one camera shot produced; only the requested images are filled in."""

    camera: CameraModel
    rgb: np.ndarray | None = None
    depth: np.ndarray | None = None  # metres along the optical axis; background = inf
    segmentation: np.ndarray | None = None  # owner ids (comani.sim.model_index.OWNER_LABELS)


_OPTION = None


def _metric_depth(buffer: np.ndarray, model: mujoco.MjModel) -> np.ndarray:
    """OpenGL reversed-Z depth buffer -> metres along the optical axis (MuJoCo's conversion)."""
    extent = model.stat.extent
    near = np.float32(model.vis.map.znear * extent)
    far = np.float32(model.vis.map.zfar * extent)
    c_coef = -(far + near) / (far - near)
    d_coef = -(np.float32(2) * far * near) / (far - near)
    c_coef = np.float32(-0.5) * c_coef - np.float32(0.5)  # reversed-Z projection
    d_coef = np.float32(-0.5) * d_coef
    return (d_coef / (buffer.astype(np.float64) + c_coef)).astype(np.float32)


def _draw(renderer: mujoco.Renderer, segmentation: bool, colour: bool
          ) -> tuple[np.ndarray | None, np.ndarray]:
    """One ``mjr_render`` of the renderer's scene, read back as (colour or None, raw depth
    buffer), bottom row first; ``segmentation`` draws in geom-id colours (the scene's flags are
    restored after)."""
    scene, context, rect = renderer._scene, renderer._mjr_context, renderer._rect
    flags = scene.flags.copy()
    if segmentation:
        scene.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = True
        scene.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = True
    try:
        if renderer._gl_context:
            renderer._gl_context.make_current()
        pixels = np.empty((rect.height, rect.width, 3), dtype=np.uint8) if colour else None
        depth = np.empty((rect.height, rect.width), dtype=np.float32)
        mujoco.mjr_render(rect, scene, context)
        mujoco.mjr_readPixels(pixels, depth, rect, context)
    finally:
        np.copyto(scene.flags, flags)
    return pixels, depth


def depth_and_segmentation(renderer: mujoco.Renderer) -> tuple[np.ndarray, np.ndarray]:
    """Depth (metres) and geom ids (-1 = background) from ONE segmentation-mode render.

    ``mujoco.Renderer`` renders twice for depth + segmentation, although its depth mode already
    draws in segmentation colours: reading both buffers of one draw halves perception's render
    cost. It relies on the Renderer's internals of mujoco 3.9 (pinned);
    ``tests/test_perception.py`` checks it against the two separate renders.
    """
    colour, depth = _draw(renderer, segmentation=True, colour=True)
    assert colour is not None
    scene = renderer._scene
    segid = (colour[..., 0].astype(np.int64) + (colour[..., 1].astype(np.int64) << 8)
             + (colour[..., 2].astype(np.int64) << 16))
    lookup = np.full(scene.ngeom + 1, -1, dtype=np.int64)
    for geom in scene.geoms[: scene.ngeom]:
        if geom.segid != -1 and geom.objtype == mujoco.mjtObj.mjOBJ_GEOM:
            lookup[geom.segid + 1] = geom.objid
    geom_ids = lookup[np.clip(segid, 0, scene.ngeom)]
    return np.flipud(_metric_depth(depth, renderer._model)), np.flipud(geom_ids)


def rgb_and_depth_buffer(renderer: mujoco.Renderer) -> tuple[np.ndarray, np.ndarray]:
    """RGB and the raw depth buffer of ONE ordinary render (what ``Renderer.render`` draws).

    The depth of an ordinary draw equals the segmentation draw's (:func:`depth_and_segmentation`)
    wherever no transparent geom is in front of an opaque one (transparent geoms write no depth
    in an ordinary draw): :func:`transparent_geoms_hidden` says when that holds.
    """
    colour, depth = _draw(renderer, segmentation=False, colour=True)
    assert colour is not None
    return np.flipud(colour), np.flipud(_metric_depth(depth, renderer._model))


def segmentation_pass_depth(renderer: mujoco.Renderer) -> np.ndarray:
    """Depth (metres) of :func:`depth_and_segmentation`'s draw, without reading the colours."""
    _, depth = _draw(renderer, segmentation=True, colour=False)
    return np.flipud(_metric_depth(depth, renderer._model))


def transparent_geoms_hidden(renderer: mujoco.Renderer, model: mujoco.MjModel,
                             data: mujoco.MjData, camera: CameraModel,
                             depth: np.ndarray) -> bool:
    """Whether every transparent geom of the scene is surely behind the opaque surfaces in
    ``depth`` (metres, image rows; background inf), so an ordinary draw's depth is the
    segmentation draw's. Conservative: a bounding sphere against the depth in its pixel box."""
    scene = renderer._scene
    for geom in scene.geoms[: scene.ngeom]:
        if geom.rgba[3] >= 1.0:
            continue
        if geom.objtype != mujoco.mjtObj.mjOBJ_GEOM or model.geom_rbound[geom.objid] <= 0:
            return False  # a decoration or an unbounded plane: no sphere to test
        radius = float(model.geom_rbound[geom.objid])
        x, y, z = camera.world_to_camera(data.geom_xpos[geom.objid][None])[0]
        if z + radius <= 0:
            continue  # behind the camera
        if z - radius <= 1e-6:
            return False
        u, v = camera.project(np.array([[x, y, z]]))[0]
        # pixels the sphere can reach from its centre's projection (bounds the off-axis ellipse)
        focal = max(camera.intrinsics[0, 0], camera.intrinsics[1, 1])
        reach = focal * radius * (1 + (abs(x) + abs(y)) / z) / (z - radius) + 2
        rows = slice(max(0, int(v - reach)), min(camera.height, int(np.ceil(v + reach)) + 1))
        cols = slice(max(0, int(u - reach)), min(camera.width, int(np.ceil(u + reach)) + 1))
        box = depth[rows, cols]
        if box.size and not np.all(box < (z - radius) * (1 - 1e-3)):
            return False
    return True


class FrameSource(Protocol):
    """What perception renders its frames with (:class:`Cameras`, or a test's stand-in)."""

    def render(self, images: frozenset[str], width: int | None = None,
               height: int | None = None, camera: str = DEFAULT_CAMERA, *,
               mesh_tolerance: float = 0.0) -> RenderedFrame:
        """The requested images of one camera at the current state (``mesh_tolerance``: see
        :meth:`Cameras.render`)."""


class Cameras:
    """The compiled model's cameras and the offscreen renderers they draw with.

    One renderer per image size, made on first use and closed by :meth:`close` (or at exit);
    the env owns one instance and reads it at the state it holds in ``data``.
    """

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, geom_owner: np.ndarray,
                 image_size: int) -> None:
        self.model, self.data = model, data
        #: Per geom: the owner id its pixels are labelled with (``ModelIndex.geom_owner``).
        self.geom_owner = geom_owner
        self.image_size = int(image_size)
        self._renderers: dict[tuple[int, int, float], mujoco.Renderer] = {}
        self._decimated: dict[float, mujoco.MjModel] = {}  # tolerance -> render-only model

    def camera_model(self, width: int | None = None, height: int | None = None,
                     camera: str = DEFAULT_CAMERA) -> CameraModel:
        """Intrinsics and the current extrinsics of ``camera`` (short or model name)."""
        width = int(width or self.image_size)
        height = int(height or self.image_size)
        camera = CAMERA_ALIASES.get(camera, camera)
        model = self.model
        cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if cam < 0:
            names = sorted({*CAMERA_ALIASES, *(mujoco.mj_id2name(
                model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam))})
            raise CoManiValueError(f"camera {camera!r} is not in the model; choose one of "
                                   f"{', '.join(names)}")
        fovy = np.deg2rad(model.cam_fovy[cam])
        focal = 0.5 * height / np.tan(0.5 * fovy)
        intrinsics = np.array([[focal, 0.0, width / 2], [0.0, focal, height / 2],
                               [0.0, 0.0, 1.0]])
        extrinsics = np.eye(4)
        extrinsics[:3, :3] = self.data.cam_xmat[cam].reshape(3, 3) @ MUJOCO_TO_OPENCV
        extrinsics[:3, 3] = self.data.cam_xpos[cam]
        return CameraModel(intrinsics, extrinsics, width, height)

    def renderer(self, width: int | None = None, height: int | None = None,
                 mesh_tolerance: float = 0.0) -> mujoco.Renderer:
        """The cached offscreen renderer for this image size; with ``mesh_tolerance`` > 0 (m),
        one whose meshes are decimated within it (:mod:`comani.sim.render_meshes`)."""
        size = (int(height or self.image_size), int(width or self.image_size))
        if max(size) > MAX_RENDER_SIZE or min(size) < 1:
            raise CoManiValueError(
                f"image size {size[1]}x{size[0]} is outside 1..{MAX_RENDER_SIZE} pixels (the "
                "offscreen buffer is sized in comani.sim.robosuite_model.MAX_RENDER_SIZE)"
            )
        tolerance = float(mesh_tolerance)
        key = (*size, tolerance)
        if key not in self._renderers:
            model = self.model
            if tolerance > 0:
                if tolerance not in self._decimated:
                    from comani.sim.render_meshes import decimated_model

                    self._decimated[tolerance] = decimated_model(model, tolerance)
                model = self._decimated[tolerance]
            self._renderers[key] = mujoco.Renderer(model, height=size[0], width=size[1])
            if len(self._renderers) == 1:
                # registered after mujoco's EGL/OSMesa exit hook, so it runs before it: a
                # renderer freed after the GL display is gone prints errors at exit
                atexit.register(self.close)
        return self._renderers[key]

    def render(self, images: frozenset[str], width: int | None = None,
               height: int | None = None, camera: str = DEFAULT_CAMERA, *,
               fewest_draws: bool = False, mesh_tolerance: float = 0.0) -> RenderedFrame:
        """Render the requested images (``rgb``, ``depth``, ``segmentation``) from one scene
        update of the model camera ``camera`` (:data:`CAMERA_ALIASES` maps the short names).

        ``mesh_tolerance`` > 0 (metres) draws depth and segmentation without RGB from meshes
        decimated within it (faster, nearly the same images; an RGB request ignores it).

        ``fewest_draws`` (``comani dataset add-obs``) gives the same arrays with less work: depth
        read from the RGB draw where that is exact (:func:`transparent_geoms_hidden`), and no
        segmentation unless it is asked for. By default a frame also carries the segmentation
        of a depth request, as the evaluator's callers have always had it.
        """
        global _OPTION
        if _OPTION is None:
            _OPTION = visible_geoms_option()
        camera = CAMERA_ALIASES.get(camera, camera)
        model = self.camera_model(width, height, camera)
        frame = RenderedFrame(model)
        if not images:
            return frame
        decimated = mesh_tolerance if "rgb" not in images else 0.0
        renderer = self.renderer(model.width, model.height, decimated)
        renderer.update_scene(self.data, camera=camera, scene_option=_OPTION)
        far = self.model.stat.extent * self.model.vis.map.zfar
        depth_only = fewest_draws and "segmentation" not in images
        if "rgb" in images and depth_only and "depth" in images:
            frame.rgb, depth = rgb_and_depth_buffer(renderer)
            depth[depth >= 0.999 * far] = np.inf
            if transparent_geoms_hidden(renderer, self.model, self.data, model, depth):
                frame.depth = depth
        elif "rgb" in images:
            frame.rgb = renderer.render().copy()
        if depth_only and "depth" in images and frame.depth is None:
            depth = segmentation_pass_depth(renderer)
            depth[depth >= 0.999 * far] = np.inf
            frame.depth = depth
        elif not depth_only and images & {"depth", "segmentation"}:
            depth, geom_ids = depth_and_segmentation(renderer)
            depth[depth >= 0.999 * far] = np.inf
            frame.depth = depth
            seg = np.zeros(geom_ids.shape, dtype=np.int32)
            hit = geom_ids >= 0
            seg[hit] = self.geom_owner[geom_ids[hit]]
            frame.segmentation = seg
        return frame

    def rgb(self, width: int | None = None, height: int | None = None) -> np.ndarray:
        """RGB (H, W, 3) uint8 from the default camera."""
        return self.render(frozenset({"rgb"}), width, height).rgb

    def close(self) -> None:
        for renderer in self._renderers.values():
            renderer.close()
        self._renderers.clear()
