"""The CoMani table scene as a robosuite environment: a Panda, a table and the six LIBERO objects.

robosuite is used to *assemble and compile* the model (robot, gripper, controller, arena, object
merging); the per-step hot path lives in :mod:`comani.sim.env`, which drives the same controller
without robosuite's observables. All six objects (also the stove and the cabinet) carry free
joints, so one compiled model serves every initial state: switching state k only writes ``qpos``.
The stove and cabinet are made heavy so the arm cannot shove them around.
"""

from __future__ import annotations

import os
import re
import sys
import types
from dataclasses import dataclass

import numpy as np

from comani.sim.assets import object_xml, shrink_textures
from comani.tasks.vocabulary import SCENE_OBJECTS, Entity

#: Table top height (world z of the surface) and size; the robot base sits at x = -0.56.
#: Policy/controller rate (robosuite ``control_freq``); 25 physics steps of 2 ms each.
CONTROL_HZ = 20
TABLE_FULL_SIZE = (0.8, 1.2, 0.05)
TABLE_OFFSET = (0.0, 0.0, 0.8)
TABLE_TOP_Z = TABLE_OFFSET[2]
#: Geom density given to the large objects so a push of the arm does not slide them (kg/m³).
HEAVY_DENSITY = {Entity.STOVE: 6000.0, Entity.WOODEN_CABINET: 3000.0}
#: Largest offscreen image a renderer may ask for.
MAX_RENDER_SIZE = 1024
#: Name of the default camera in the compiled model.
DEFAULT_CAMERA = "comani_shoulder"


@dataclass(frozen=True)
class CameraSpec:
    """A camera looking over the robot's shoulder: image-right is world -y (the robot's right)."""

    #: position behind and above the robot base (at x = -0.56), on the robot's centre line
    pos: tuple[float, float, float] = (-0.9, 0.0, 2.3)
    #: pitch below the horizontal (radians) of the viewing direction, which points along +x
    pitch: float = 0.95
    #: vertical field of view (degrees); the image is square by default
    fovy: float = 45.0

    def rotation(self) -> np.ndarray:
        """Camera-to-world rotation, MuJoCo camera axes (x right, y up, looking along -z)."""
        forward = np.array([np.cos(self.pitch), 0.0, -np.sin(self.pitch)])
        right = np.array([0.0, -1.0, 0.0])  # image-right = world -y, by construction
        up = np.cross(right, forward)
        return np.stack([right, up, -forward], axis=1)


def _matrix_to_quat(rot: np.ndarray) -> np.ndarray:
    import mujoco

    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.asarray(rot, dtype=float).reshape(-1))
    return quat


def _fast_render_xml(xml: str) -> str:
    """CPU-friendly visual settings that must be in the XML before any render context exists."""
    visual = (
        f'<visual><quality offsamples="0"/>'
        f'<global offwidth="{MAX_RENDER_SIZE}" offheight="{MAX_RENDER_SIZE}"/></visual>'
    )
    xml = re.sub(r"<visual>.*?</visual>", "", xml, flags=re.S)
    return xml.replace("</asset>", "</asset>" + visual, 1) if "</asset>" in xml else xml


def _quiet_robosuite() -> None:
    """Keep robosuite's console to errors (``COMANI_ROBOSUITE_LOG=1`` restores it).

    Each import and env prints a dozen harmless lines (no private macro file, robosuite_models
    and mink absent, controller parts a Panda does not have). robosuite reads its log level
    from ``robosuite.macros_private``, so we provide that module before robosuite is imported.
    """
    if os.environ.get("COMANI_ROBOSUITE_LOG") or "robosuite" in sys.modules:
        return
    private = types.ModuleType("robosuite.macros_private")
    private.CONSOLE_LOGGING_LEVEL = "ERROR"
    sys.modules.setdefault("robosuite.macros_private", private)


def make_robosuite_env(control: str = "absolute", seed: int = 0, camera: CameraSpec | None = None):
    """Build (compile) the robosuite environment; a few seconds, dominated by textures."""
    _quiet_robosuite()
    import robosuite  # noqa: F401  (registers environments and controllers)
    from robosuite.controllers import load_composite_controller_config
    from robosuite.environments.manipulation.manipulation_env import ManipulationEnv
    from robosuite.models.arenas import TableArena
    from robosuite.models.objects import MujocoXMLObject
    from robosuite.models.tasks import ManipulationTask

    if control not in ("absolute", "delta"):
        raise ValueError(f"control must be 'absolute' or 'delta', got {control!r}")
    camera = camera or CameraSpec()

    config = load_composite_controller_config(controller="BASIC", robot="Panda")
    arm = config["body_parts"]["right"]
    arm["input_type"] = control
    arm["input_ref_frame"] = "world"

    class CoManiTable(ManipulationEnv):
        """Six LIBERO objects on a table in front of a Panda (assembly only, no task logic)."""

        def __init__(self) -> None:
            self.objects: dict[Entity, MujocoXMLObject] = {}
            super().__init__(
                robots="Panda",
                controller_configs=config,
                gripper_types="default",
                initialization_noise=None,
                use_camera_obs=False,
                has_renderer=False,
                has_offscreen_renderer=False,
                control_freq=CONTROL_HZ,
                lite_physics=True,
                horizon=10**9,
                ignore_done=True,
                hard_reset=False,
                seed=seed,
            )

        def _load_model(self) -> None:
            super()._load_model()
            robot = self.robots[0].robot_model
            robot.set_base_xpos(robot.base_xpos_offset["table"](TABLE_FULL_SIZE[0]))
            arena = TableArena(
                table_full_size=TABLE_FULL_SIZE, table_offset=TABLE_OFFSET, has_legs=True
            )
            arena.set_origin([0, 0, 0])
            arena.set_camera(
                DEFAULT_CAMERA, camera.pos, _matrix_to_quat(camera.rotation()),
                camera_attribs={"fovy": str(camera.fovy)},
            )
            for entity in SCENE_OBJECTS:
                obj = MujocoXMLObject(
                    str(object_xml(entity)), name=entity.value,
                    joints=[{"type": "free", "name": "free", "damping": "0.0005"}],
                    obj_type="all", duplicate_collision_geoms=False,
                )
                if entity in HEAVY_DENSITY:
                    for geom in obj.get_obj().iter("geom"):
                        if geom.get("group", "0") == "0":
                            geom.set("density", str(HEAVY_DENSITY[entity]))
                self.objects[entity] = obj
            self.model = ManipulationTask(
                mujoco_arena=arena,
                mujoco_robots=[r.robot_model for r in self.robots],
                mujoco_objects=list(self.objects.values()),
            )

        def _initialize_sim(self, xml_string: str | None = None) -> None:
            xml = _fast_render_xml(shrink_textures(xml_string or self.model.get_xml()))
            self.compiled_xml = xml
            super()._initialize_sim(xml)

        def reward(self, action=None) -> float:  # robosuite requires it; CoMani judges elsewhere
            return 0.0

    return CoManiTable()
