"""The CoMani environment: matched initial scenes, a lean 20 Hz control step, oracle perception.

robosuite builds the model and provides the OSC pose controller; :meth:`CoManiEnv.step` then runs
only ``mj_step1 -> controller -> mj_step2`` for each physics substep, skipping robosuite's
observables, rewards and extra ``mj_forward`` calls (robosuite's own ``env.step`` costs ~4x the
physics). Observations are built from MuJoCo's arrays directly, and cameras are rendered only
when a key asks for them.

The public frame of the tool centre point (TCP) is the one of ``comani.sim.gripper_keypoints``:
z along the approach direction, y along the finger-opening direction (towards the left finger).
The controller's grip site has x along the opening instead, so the env converts between the two;
``eef_quat`` and the action's orientation are both in the TCP frame.

The env owns the simulation state and decides nothing about what is observed: the caller sets
the observation keys (:meth:`CoManiEnv.set_observation_keys`); the cameras
(:class:`comani.sim.camera.Cameras`) render, and perception turns the renders and the world state
into points (:class:`comani.sim.perception.Perception`, which never sees the env).
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import mujoco
import numpy as np

from comani.errors import CoManiValueError
from comani.protocol import ACTION_DIM, PROPRIO_KEYS
from comani.sim.camera import Cameras
from comani.sim.controller import OperationalSpaceController
from comani.sim.model_index import (
    FINGER_BODIES,
    GRIPPER,
    OWNER_ID,
    OWNER_LABELS,
    POSED_ENTITIES,
    ModelIndex,
)
from comani.sim.model_index import entity_geometry as _entity_geometry
from comani.sim.perception import Perception
from comani.sim.robosuite_model import CameraSpec, make_robosuite_env
from comani.sim.rotations import matrix_to_quat, matrix_to_rotvec, rotvec_to_matrix
from comani.sim.scene_sets import SceneSet, load_scene_set
from comani.sim.state import TABLE, EntityGeometry, Pose, WorldState
from comani.tasks.registry import Subtask, Task
from comani.tasks.vocabulary import Entity, Suite

#: Rotation from the controller's grip-site frame to the public TCP frame (+90° about z).
SITE_TO_TCP = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
#: Home arm posture: the TCP 0.5 m above the table, pointing straight down, with the arm kept
#: slim in the default camera's view (robosuite's own start pose hides the stove behind it).
HOME_JOINTS = np.array([0.0, -0.7, 0.0, -2.6, 0.0, 1.9, np.pi / 4])
#: Panda finger joint travel: each finger slides 0..0.04 m, so the opening is 0..0.08 m.
MAX_OPENING = 0.08
#: Keys the env can add on request (everything else is proprioceptive and always present).
CAMERA_KEYS = frozenset(
    {"rgb", "depth", "segmentation", "actor_points", "patient_points", "target_points",
     "scene_points", "cam_extrinsics", "cam_intrinsics"}
)
#: Contact labels worth reporting (unlabelled geoms are left out). "robot" (arm, hand and palm
#: links) counts: an object resting against the palm is not released.
_CONTACT_OWNERS = frozenset(
    OWNER_ID[label] for label in (*(e.value for e in POSED_ENTITIES), GRIPPER, TABLE, "robot")
)


class CoManiEnv:
    """One compiled scene for a whole suite; ``reset(task, k)`` loads matched initial state k."""

    def __init__(
        self,
        suite: Suite | str,
        *,
        camera: bool = False,
        image_size: int = 128,
        control: str = "absolute",
        seed: int = 0,
        camera_spec: CameraSpec | None = None,
        perception: Perception | None = None,
    ) -> None:
        self.suite = Suite.parse(suite)
        self.control = control
        self.image_size = int(image_size)
        self.camera_spec = camera_spec or CameraSpec()
        self.seed = int(seed)
        self._rs = make_robosuite_env(control=control, seed=seed, camera=self.camera_spec)
        self._rs.reset()
        self.model: mujoco.MjModel = self._rs.sim.model._model
        self.data: mujoco.MjData = self._rs.sim.data._data
        self.index = ModelIndex.build(self.model)
        #: The model's cameras and their renderers (closed by :meth:`close`).
        self.cameras = Cameras(self.model, self.data, self.index.geom_owner, self.image_size)
        self.n_substeps = round(self._rs.control_timestep / self.model.opt.timestep)
        self._cpu_friendly_visuals()

        # The "home" configuration: HOME_JOINTS, gripper fully open.
        self._home_qpos = self.data.qpos.copy()
        self._home_qpos[self.index.arm_qpos] = HOME_JOINTS
        self._home_qpos[self.index.finger_qpos] = [MAX_OPENING / 2, -MAX_OPENING / 2]
        self.controller = OperationalSpaceController(
            self.model, self.data, site=self.index.tcp_site, arm_dofs=self.index.arm_dofs,
            arm_actuators=self.index.arm_actuators, finger_actuators=self.index.finger_actuators,
            home_qpos=self._home_qpos, arm_qpos=self.index.arm_qpos, control=control,
        )
        mujoco.mj_forward(self.model, self.data)
        self.geometry: dict[Entity, EntityGeometry] = _entity_geometry(
            self.model, self.data, self.index
        )
        #: Per geom: 0 = left finger (or its pad), 1 = right finger, -1 = neither.
        self._finger_side = _finger_sides(self.model)

        self.task: Task | None = None
        self.subtask: Subtask | None = None
        self.init_index: int | None = None
        self.step_count = 0
        self._observation_keys: frozenset[str] = (
            frozenset({"rgb"}) if camera else frozenset()
        )
        self._scene_set: SceneSet | None = None
        self._perception = perception

    # ------------------------------------------------------------------ model / state
    def _cpu_friendly_visuals(self) -> None:
        """No shadows, no reflections: they dominate software-rendering cost and are never read."""
        self.model.light_castshadow[:] = 0
        self.model.mat_reflectance[:] = 0.0

    def model_xml(self) -> str:
        """The exact XML this model was compiled from (robomimic's per-demo ``model_file``)."""
        return self._rs.compiled_xml

    def get_state(self) -> np.ndarray:
        """Flattened MuJoCo state ``[time, qpos, qvel]`` (robosuite/robomimic's layout)."""
        return np.concatenate([[self.data.time], self.data.qpos, self.data.qvel])

    def set_state(self, state: np.ndarray) -> None:
        """Restore :meth:`get_state` output; the controller then holds the restored pose."""
        state = np.asarray(state, dtype=float)
        nq, nv = self.model.nq, self.model.nv
        if state.shape != (1 + nq + nv,):
            raise ValueError(f"state must have shape ({1 + nq + nv},), got {state.shape}")
        self.data.time = state[0]
        self.data.qpos[:] = state[1 : 1 + nq]
        self.data.qvel[:] = state[1 + nq :]
        self.data.act[:] = 0.0
        mujoco.mj_forward(self.model, self.data)
        self._reset_controller()

    def _reset_controller(self) -> None:
        """Make the controller's goal the current pose and the gripper command match the fingers."""
        # the gripper set point integrates in [-1, 1] (-1 open); start it where the fingers are
        self.controller.hold(1.0 - 2.0 * self.gripper_opening() / MAX_OPENING)

    # ------------------------------------------------------------------ episode control
    def set_observation_keys(self, keys: Iterable[str]) -> None:
        """Which non-proprioceptive keys every observation carries (the policy's list)."""
        keys = frozenset(keys) - PROPRIO_KEYS
        unknown = keys - CAMERA_KEYS
        if unknown:
            raise CoManiValueError(
                f"unknown observation keys {sorted(unknown)}; available: {sorted(CAMERA_KEYS)}"
            )
        self._observation_keys = keys

    @property
    def scene_set(self) -> SceneSet:
        """The suite's matched initial states (loaded on first use)."""
        if self._scene_set is None:
            self._scene_set = load_scene_set(self.suite)
        return self._scene_set

    def reset(self, task: Task, init_index: int) -> dict[str, Any]:
        """Start ``task`` from matched initial state ``init_index`` (same scene for every task)."""
        if task.suite is not self.suite:
            raise CoManiValueError(
                f"{task.label} belongs to {task.suite.title}, but this env holds "
                f"{self.suite.title}'s scenes; make_env({task.suite.value!r}) for it"
            )
        state = self.scene_set.state(init_index)
        self.apply_placements(state.placements(), state.knob_angle)
        self.task, self.init_index = task, int(init_index)
        self.set_subtask(task.subtasks[0])
        if self._perception is not None:
            self._perception.reset()
            # the same (seed, k) samples the same points, whatever ran before
            self._perception.rng = np.random.default_rng([self.seed, self.init_index])
        return self.observe(self._observation_keys)

    def apply_placements(self, placements: dict[Entity, np.ndarray], knob_angle: float) -> None:
        """Robot home, gripper open, objects at the given (pos, wxyz) placements, all at rest."""
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:] = self._home_qpos
        for entity, placement in placements.items():
            address = self.index.free_qpos[entity]
            self.data.qpos[address : address + 7] = placement
        self.data.qpos[self.index.knob_qpos] = knob_angle
        mujoco.mj_forward(self.model, self.data)
        self._reset_controller()
        self.step_count = 0

    def set_subtask(self, subtask: Subtask) -> None:
        """Which entities perception treats as patient and target (CoMani-Seq switches these)."""
        self.subtask = subtask

    def step(self, action: np.ndarray) -> tuple[dict[str, Any], dict[str, Any]]:
        """One 20 Hz control step: ``obs, info`` with ``info["world"]`` the new WorldState."""
        action = np.asarray(action, dtype=float).reshape(-1)
        if action.shape != (ACTION_DIM,) or not np.all(np.isfinite(action)):
            raise CoManiValueError(f"action must be {ACTION_DIM} finite numbers, got {action!r}")
        self.advance(self._controller_action(action))
        world = self.world_state()
        obs = self.observe(self._observation_keys, world=world)
        return obs, {"world": world}

    def _controller_action(self, action: np.ndarray) -> np.ndarray:
        """Our action -> robosuite's OSC input (TCP-frame orientation -> grip-site frame)."""
        out = action.copy()
        out[6] = np.clip(out[6], -1.0, 1.0)
        if self.control == "absolute":
            site_rot = rotvec_to_matrix(action[3:6]) @ SITE_TO_TCP.T
            out[3:6] = matrix_to_rotvec(site_rot)
        return out

    def advance(self, controller_action: np.ndarray) -> None:
        """The lean step: per substep only ``mj_step1``, the OSC/gripper update, ``mj_step2``."""
        model, data, controller = self.model, self.data, self.controller
        controller.set_action(controller_action)
        for _ in range(self.n_substeps):
            mujoco.mj_step1(model, data)
            controller.apply()
            mujoco.mj_step2(model, data)
        mujoco.mj_forward(model, data)  # positions/contacts consistent with the new state
        self.step_count += 1

    # ------------------------------------------------------------------ state readout
    def tcp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """(position, 3x3 rotation) of the TCP in the world, in the public TCP frame."""
        site = self.index.tcp_site
        rot = self.data.site_xmat[site].reshape(3, 3) @ SITE_TO_TCP
        return self.data.site_xpos[site].copy(), rot

    def gripper_opening(self) -> float:
        """Distance between the fingers (sum of the two finger joint travels), metres."""
        left, right = self.data.qpos[self.index.finger_qpos]
        return float(left - right)

    def knob_angle(self) -> float:
        return float(self.data.qpos[self.index.knob_qpos])

    def entity_pose(self, entity: Entity) -> Pose:
        body = self.index.body[entity]
        return Pose(self.data.xpos[body].copy(), self.data.xquat[body].copy())

    def contacts(self) -> frozenset[tuple[str, str]]:
        """Pairs of touching owners (entities, "gripper", "table"), each pair sorted."""
        ncon = self.data.ncon
        if ncon == 0:
            return frozenset()
        geoms = self.data.contact.geom[:ncon]
        touching = self.data.contact.dist[:ncon] <= 1e-4
        owners = self.index.geom_owner[geoms[touching]]
        pairs = set()
        for a, b in owners:
            if a != b and a in _CONTACT_OWNERS and b in _CONTACT_OWNERS:
                pairs.add(tuple(sorted((OWNER_LABELS[a], OWNER_LABELS[b]))))
        return frozenset(pairs)

    def pinched(self) -> frozenset[str]:
        """Entities touched by the left *and* the right finger at once (held between them when
        the fingers are apart; the checkers add that condition)."""
        ncon = self.data.ncon
        if ncon == 0:
            return frozenset()
        geoms = self.data.contact.geom[:ncon][self.data.contact.dist[:ncon] <= 1e-4]
        sides: dict[str, set[int]] = {}
        for pair in geoms:
            for finger_geom, other in (pair, pair[::-1]):
                side = self._finger_side[finger_geom]
                owner = self.index.geom_owner[other]
                if side >= 0 and owner in _CONTACT_OWNERS and self._finger_side[other] < 0:
                    sides.setdefault(OWNER_LABELS[owner], set()).add(int(side))
        return frozenset(label for label, touched in sides.items()
                         if len(touched) == 2 and label != GRIPPER)

    def world_state(self) -> WorldState:
        pos, rot = self.tcp_pose()
        return WorldState(
            step=self.step_count,
            poses={e: self.entity_pose(e) for e in POSED_ENTITIES},
            knob_angle=self.knob_angle(),
            eef=Pose(pos, matrix_to_quat(rot)),
            gripper_opening=self.gripper_opening(),
            contacts=self.contacts(),
            pinched=self.pinched(),
            eef_rotation=rot,
        )

    def proprio(self, world: WorldState | None = None) -> dict[str, Any]:
        world = world or self.world_state()
        return {
            "eef_pos": world.eef.pos,
            "eef_quat": world.eef.quat,
            "gripper_opening": np.array([world.gripper_opening]),
            "joint_pos": self.data.qpos[self.index.arm_qpos].copy(),
            "object_poses": np.stack(
                [np.concatenate([world.poses[e].pos, world.poses[e].quat]) for e in POSED_ENTITIES]
            ),
            "object_names": np.array([e.value for e in POSED_ENTITIES]),
            "knob_angle": np.array([world.knob_angle]),
        }

    # ------------------------------------------------------------------ rendering
    def render(self, width: int | None = None, height: int | None = None) -> np.ndarray:
        """RGB (H, W, 3) uint8 from the default camera."""
        return self.cameras.rgb(width, height)

    def observe(self, keys: Iterable[str], world: WorldState | None = None) -> dict[str, Any]:
        """Proprioception plus exactly the requested camera/perception keys (``world``: the
        current state's WorldState when the caller has it already)."""
        world = world or self.world_state()
        obs = self.proprio(world)
        keys = frozenset(keys) - PROPRIO_KEYS
        if keys:
            obs.update(self.perception.observe(self.cameras, world, self.geometry, self.subtask,
                                               keys))
        return obs

    def capture_entity_points(self) -> None:
        """Perceive the entity points now for the next observation (``delay_steps`` latency)."""
        self.perception.capture(self.cameras, self.world_state(), self.geometry, self.subtask)

    @property
    def perception(self) -> Perception:
        """The perception pipeline (oracle by default; see comani.sim.perception)."""
        if self._perception is None:
            self._perception = Perception(
                rng=np.random.default_rng([self.seed, self.init_index or 0])
            )
        return self._perception

    def set_perception(self, perception: Perception) -> None:
        """Replace the perception pipeline (a ``--perception`` setting); it perceives the
        current subtask and is reset, with the episode's seed, by the next :meth:`reset`."""
        self._perception = perception

    def close(self) -> None:
        self.cameras.close()
        self._rs.close()

    def __enter__(self) -> CoManiEnv:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _finger_sides(model: mujoco.MjModel) -> np.ndarray:
    """0 for the geoms of the left finger's body subtree, 1 for the right one's, else -1."""
    fingers = {mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name): side
               for side, name in enumerate(FINGER_BODIES)}
    body_side = np.full(model.nbody, -1, dtype=np.int32)
    for body in range(model.nbody):
        cursor = body
        while cursor > 0 and cursor not in fingers:
            cursor = model.body_parentid[cursor]
        body_side[body] = fingers.get(cursor, -1)
    return body_side[model.geom_bodyid]


def make_env(
    suite: Suite | str,
    *,
    camera: bool = False,
    image_size: int = 128,
    control: str = "absolute",
    seed: int = 0,
    **kwargs: Any,
) -> CoManiEnv:
    """Build the suite's scene (a few seconds). ``camera=True`` adds ``rgb`` to every obs."""
    return CoManiEnv(suite, camera=camera, image_size=image_size, control=control, seed=seed,
                     **kwargs)
