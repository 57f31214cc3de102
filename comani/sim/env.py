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

import functools
from collections.abc import Iterable
from typing import Any

import mujoco
import numpy as np

from comani.errors import CoManiValueError
from comani.protocol import ACTION_DIM, STATE_KEYS, VIEW_RGB_KEYS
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
_SITE_TO_TCP_T = SITE_TO_TCP.T
#: ``object_names`` of every observation (rows of ``object_poses``).
_OBJECT_NAMES = np.array([e.value for e in POSED_ENTITIES])
#: Home arm posture: the TCP 0.5 m above the table, pointing straight down, with the arm kept
#: slim in the default camera's view (robosuite's own start pose hides the stove behind it).
HOME_JOINTS = np.array([0.0, -0.7, 0.0, -2.6, 0.0, 1.9, np.pi / 4])
#: Panda finger joint travel: each finger slides 0..0.04 m, so the opening is 0..0.08 m.
MAX_OPENING = 0.08
#: Keys the env can add on request (everything else is proprioceptive and always present).
CAMERA_KEYS = frozenset(
    {"rgb", "depth", "segmentation", "actor_points", "patient_points", "target_points",
     "scene_points", "cam_extrinsics", "cam_intrinsics", *VIEW_RGB_KEYS}
)
#: Contact labels worth reporting (unlabelled geoms are left out). "robot" (arm, hand and palm
#: links) counts: an object resting against the palm is not released.
_CONTACT_OWNERS = frozenset(
    OWNER_ID[label] for label in (*(e.value for e in POSED_ENTITIES), GRIPPER, TABLE, "robot")
)
#: The same as a lookup table by owner id.
_IS_CONTACT_OWNER = tuple(i in _CONTACT_OWNERS for i in range(len(OWNER_LABELS)))
_GRIPPER_ID = OWNER_ID[GRIPPER]
_NO_GEOM_PAIRS = np.zeros((0, 2), dtype=np.int32)


@functools.cache
def _owner_pair(code: int) -> tuple[str, str] | None:
    """The sorted label pair that a contact between owner ids ``divmod(code, len(OWNER_LABELS))``
    reports, or None (an owner touching itself, or an owner that is not reported)."""
    first, second = divmod(code, len(OWNER_LABELS))
    if first == second or not (_IS_CONTACT_OWNER[first] and _IS_CONTACT_OWNER[second]):
        return None
    return tuple(sorted((OWNER_LABELS[first], OWNER_LABELS[second])))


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
        self._forward()
        self.geometry: dict[Entity, EntityGeometry] = _entity_geometry(
            self.model, self.data, self.index
        )
        #: Per geom: 0 = left finger (or its pad), 1 = right finger, -1 = neither.
        self._finger_side = _finger_sides(self.model)
        self._posed_bodies = np.array([self.index.body[e] for e in POSED_ENTITIES])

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
        self._forward()
        self._reset_controller()

    def _reset_controller(self) -> None:
        """Make the controller's goal the current pose and the gripper command match the fingers."""
        # the gripper set point integrates in [-1, 1] (-1 open); start it where the fingers are
        self.controller.hold(1.0 - 2.0 * self.gripper_opening() / MAX_OPENING)

    # ------------------------------------------------------------------ episode control
    def set_observation_keys(self, keys: Iterable[str]) -> None:
        """Which non-proprioceptive keys every observation carries (the policy's list)."""
        keys = frozenset(keys) - STATE_KEYS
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
        self._forward()
        self._reset_controller()
        self.step_count = 0

    def set_subtask(self, subtask: Subtask) -> None:
        """Which entities perception treats as patient and target (CoMani-Seq switches these)."""
        self.subtask = subtask

    def step(self, action: np.ndarray) -> tuple[dict[str, Any], dict[str, Any]]:
        """One 20 Hz control step: ``obs, info`` with ``info["world"]`` the new WorldState."""
        action = np.asarray(action, dtype=float).reshape(-1)
        if action.shape != (ACTION_DIM,) or not np.isfinite(action).all():
            raise CoManiValueError(f"action must be {ACTION_DIM} finite numbers, got {action!r}")
        self.advance(self._controller_action(action))
        world = self.world_state()
        obs = self.observe(self._observation_keys, world=world)
        return obs, {"world": world}

    def _controller_action(self, action: np.ndarray) -> np.ndarray:
        """Our action -> robosuite's OSC input (TCP-frame orientation -> grip-site frame)."""
        out = action.copy()
        out[6] = min(max(float(out[6]), -1.0), 1.0)  # np.clip's value (the action is finite)
        if self.control == "absolute":
            site_rot = rotvec_to_matrix(action[3:6]).dot(_SITE_TO_TCP_T)  # the BLAS call of @
            out[3:6] = matrix_to_rotvec(site_rot)
        return out

    def advance(self, controller_action: np.ndarray) -> None:
        """The lean step: per substep only ``mj_step1``, the OSC/gripper update, ``mj_step2``.

        The first substep skips ``mj_step1`` while the state is the one the last
        :meth:`_forward` left: its position and velocity stages are then exactly what
        ``mj_step1`` would compute again (qpos, qvel, act, mocap and equality flags are
        compared; a changed *model* needs ``mj_forward``, as MuJoCo's own API asks).
        """
        model, data, controller = self.model, self.data, self.controller
        controller.set_action(controller_action)
        if self._state_key() != self._forwarded:
            mujoco.mj_step1(model, data)
        controller.apply()
        mujoco.mj_step2(model, data)
        for _ in range(self.n_substeps - 1):
            mujoco.mj_step1(model, data)
            controller.apply()
            mujoco.mj_step2(model, data)
        self._forward()  # positions/contacts consistent with the new state
        self.step_count += 1

    def _state_key(self) -> tuple[bytes, ...]:
        """What ``mj_step1``'s stages read from ``MjData`` (the model aside)."""
        data = self.data
        return (data.qpos.tobytes(), data.qvel.tobytes(), data.act.tobytes(),
                data.mocap_pos.tobytes(), data.mocap_quat.tobytes(), data.eq_active.tobytes())

    def _forward(self) -> None:
        """``mj_forward``, remembering the state it was computed for (see :meth:`advance`)."""
        mujoco.mj_forward(self.model, self.data)
        self._forwarded = self._state_key()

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

    def _touching_geoms(self) -> np.ndarray:
        """(k, 2) geom ids of the contacts within 0.1 mm (what contacts and pinches count)."""
        ncon = self.data.ncon
        if ncon == 0:
            return _NO_GEOM_PAIRS
        contact = self.data.contact
        return contact.geom[:ncon][contact.dist[:ncon] <= 1e-4]

    def contacts(self, touching: np.ndarray | None = None) -> frozenset[tuple[str, str]]:
        """Pairs of touching owners (entities, "gripper", "table"), each pair sorted.

        ``touching``: :meth:`_touching_geoms`, when the caller has it already."""
        geoms = self._touching_geoms() if touching is None else touching
        if len(geoms) == 0:
            return frozenset()
        owners = self.index.geom_owner[geoms]
        codes = set((owners[:, 0] * len(OWNER_LABELS) + owners[:, 1]).tolist())
        pairs = {_owner_pair(code) for code in codes}
        pairs.discard(None)
        return frozenset(pairs)

    def pinched(self, touching: np.ndarray | None = None) -> frozenset[str]:
        """Entities touched by the left *and* the right finger at once (held between them when
        the fingers are apart; the checkers add that condition).

        ``touching``: :meth:`_touching_geoms`, when the caller has it already."""
        geoms = self._touching_geoms() if touching is None else touching
        if len(geoms) == 0:
            return frozenset()
        side = self._finger_side[geoms]
        if side.max() < 0:  # no finger touches anything
            return frozenset()
        rows = np.flatnonzero(side.max(axis=1) >= 0)
        sides: dict[int, set[int]] = {}
        # a finger geom on one side of a contact, a reported non-finger owner on the other
        for (side_a, side_b), (owner_a, owner_b) in zip(
                side[rows].tolist(), self.index.geom_owner[geoms[rows]].tolist(), strict=True):
            if side_a >= 0 and side_b < 0 and _IS_CONTACT_OWNER[owner_b]:
                sides.setdefault(owner_b, set()).add(side_a)
            if side_b >= 0 and side_a < 0 and _IS_CONTACT_OWNER[owner_a]:
                sides.setdefault(owner_a, set()).add(side_b)
        return frozenset(OWNER_LABELS[owner] for owner, both in sides.items()
                         if len(both) == 2 and owner != _GRIPPER_ID)

    def world_state(self) -> WorldState:
        pos, rot = self.tcp_pose()
        touching = self._touching_geoms()
        positions = self.data.xpos[self._posed_bodies]  # gathered copies, a row per entity
        quats = self.data.xquat[self._posed_bodies]
        return WorldState(
            step=self.step_count,
            poses={e: Pose(p, q) for e, p, q in zip(POSED_ENTITIES, positions, quats,
                                                     strict=True)},
            knob_angle=self.knob_angle(),
            eef=Pose(pos, matrix_to_quat(rot)),
            gripper_opening=self.gripper_opening(),
            contacts=self.contacts(touching),
            pinched=self.pinched(touching),
            eef_rotation=rot,
        )

    def proprio(self, world: WorldState | None = None) -> dict[str, Any]:
        world = world or self.world_state()
        return {
            "eef_pos": world.eef.pos,
            "eef_quat": world.eef.quat,
            "gripper_opening": np.array([world.gripper_opening]),
            "joint_pos": self.data.qpos[self.index.arm_qpos].copy(),
            "object_poses": np.array(
                [world.poses[e].pos.tolist() + world.poses[e].quat.tolist()
                 for e in POSED_ENTITIES]
            ),
            "object_names": _OBJECT_NAMES.copy(),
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
        keys = frozenset(keys) - STATE_KEYS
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
