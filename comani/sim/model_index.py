"""Name and id lookups into the compiled model, computed once per model.

Everything the hot path needs (qpos addresses, geom -> entity tables, the TCP site) is resolved
here, so stepping, contact extraction and segmentation never search names at run time.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from comani.sim.state import TABLE, EntityGeometry
from comani.tasks.vocabulary import SCENE_OBJECTS, Entity

#: Entities that have a pose in :class:`~comani.sim.state.WorldState` (the six objects + knob).
POSED_ENTITIES: tuple[Entity, ...] = (*SCENE_OBJECTS, Entity.STOVE_KNOB)
#: Owner label for gripper fingers and pads in contact pairs and segmentation.
GRIPPER = Entity.GRIPPER.value
TCP_SITE = "gripper0_right_grip_site"
KNOB_JOINT = "stove_button"
KNOB_BODY = "stove_button"
FINGER_BODIES = ("gripper0_right_leftfinger", "gripper0_right_rightfinger")
TABLE_GEOM = "table_collision"
#: Segmentation / contact owner labels, in id order (0 = nothing we track).
OWNER_LABELS: tuple[str, ...] = (
    "none", *(e.value for e in POSED_ENTITIES), GRIPPER, TABLE, "robot",
)
OWNER_ID = {label: i for i, label in enumerate(OWNER_LABELS)}


def _name(model: mujoco.MjModel, kind: mujoco.mjtObj, index: int) -> str:
    return mujoco.mj_id2name(model, kind, index) or ""


@dataclass
class ModelIndex:
    """Resolved ids for one compiled CoMani model."""

    body: dict[Entity, int]  # root body of each posed entity
    free_qpos: dict[Entity, int]  # qpos address of each scene object's free joint
    free_dof: dict[Entity, int]  # qvel address of each free joint
    knob_qpos: int
    knob_dof: int
    tcp_site: int
    arm_qpos: np.ndarray  # (7,)
    arm_dofs: np.ndarray  # (7,) qvel addresses of the arm joints
    arm_actuators: np.ndarray  # (7,) torque actuators
    finger_actuators: np.ndarray  # (2,) position actuators, left then right
    finger_qpos: np.ndarray  # (2,) left (+), right (-)
    geom_owner: np.ndarray  # (ngeom,) OWNER_ID of every geom
    robot_bodies: frozenset[int]

    @classmethod
    def build(cls, model: mujoco.MjModel) -> ModelIndex:
        def body_id(name: str) -> int:
            index = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
            if index < 0:
                raise KeyError(f"body {name!r} is not in the CoMani model")
            return index

        def joint(name: str) -> tuple[int, int]:
            index = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
            if index < 0:
                raise KeyError(f"joint {name!r} is not in the CoMani model")
            return int(model.jnt_qposadr[index]), int(model.jnt_dofadr[index])

        bodies = {e: body_id(f"{e.value}_main") for e in SCENE_OBJECTS}
        bodies[Entity.STOVE_KNOB] = body_id(KNOB_BODY)
        free = {e: joint(f"{e.value}_free") for e in SCENE_OBJECTS}
        knob_qpos, knob_dof = joint(KNOB_JOINT)
        arm = np.array([joint(f"robot0_joint{i}") for i in range(1, 8)])

        def actuator(name: str) -> int:
            index = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, name)
            if index < 0:
                raise KeyError(f"actuator {name!r} is not in the CoMani model")
            return index

        fingers = np.array([joint(f"gripper0_right_finger_joint{i}")[0] for i in (1, 2)])

        # Owner of each body: walk up to the nearest labelled ancestor.
        labelled = {bodies[e]: OWNER_ID[e.value] for e in POSED_ENTITIES}
        for name in FINGER_BODIES:
            labelled[body_id(name)] = OWNER_ID[GRIPPER]
        body_owner = np.zeros(model.nbody, dtype=np.int32)
        robot_bodies = set()
        for b in range(model.nbody):
            cursor = b
            while cursor > 0 and cursor not in labelled:
                cursor = int(model.body_parentid[cursor])
            body_owner[b] = labelled.get(cursor, 0)
            name = _name(model, mujoco.mjtObj.mjOBJ_BODY, b)
            if name.startswith(("robot0_", "gripper0_")):
                robot_bodies.add(b)
                if body_owner[b] == 0:
                    body_owner[b] = OWNER_ID["robot"]
        geom_owner = body_owner[model.geom_bodyid].copy()
        table = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, TABLE_GEOM)
        if table >= 0:
            geom_owner[table] = OWNER_ID[TABLE]
        tcp = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, TCP_SITE)
        return cls(
            body=bodies,
            free_qpos={e: q for e, (q, _) in free.items()},
            free_dof={e: d for e, (_, d) in free.items()},
            knob_qpos=knob_qpos,
            knob_dof=knob_dof,
            tcp_site=tcp,
            arm_qpos=arm[:, 0],
            arm_dofs=arm[:, 1],
            arm_actuators=np.array([actuator(f"robot0_torq_j{i}") for i in range(1, 8)]),
            finger_actuators=np.array(
                [actuator(f"gripper0_right_gripper_finger_joint{i}") for i in (1, 2)]
            ),
            finger_qpos=fingers,
            geom_owner=geom_owner,
            robot_bodies=frozenset(robot_bodies),
        )

    def entity_geoms(self, entity: Entity, collision_only: bool,
                     model: mujoco.MjModel) -> np.ndarray:
        """Geom ids owned by ``entity`` (its collision geoms, or all of them)."""
        ids = np.flatnonzero(self.geom_owner == OWNER_ID[entity.value])
        if collision_only:
            ids = ids[(model.geom_contype[ids] != 0) | (model.geom_conaffinity[ids] != 0)]
        return ids


def entity_geometry(
    model: mujoco.MjModel, data: mujoco.MjData, index: ModelIndex
) -> dict[Entity, EntityGeometry]:
    """Axis-aligned collision boxes of every posed entity in its own body frame.

    Computed from ``geom_aabb`` (each geom's local box) at the current configuration, which is
    the default one right after a reset (drawers closed, knob at its reset angle).
    """
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    out: dict[Entity, EntityGeometry] = {}
    for entity in POSED_ENTITIES:
        body = index.body[entity]
        body_rot = data.xmat[body].reshape(3, 3)
        body_pos = data.xpos[body]
        points = []
        for g in index.entity_geoms(entity, collision_only=True, model=model):
            center, half = model.geom_aabb[g, :3], model.geom_aabb[g, 3:]
            local = center + corners * half  # geom frame
            world = local @ data.geom_xmat[g].reshape(3, 3).T + data.geom_xpos[g]
            points.append((world - body_pos) @ body_rot)  # body frame
        if not points:
            raise ValueError(f"{entity.value} has no collision geoms in the model")
        stacked = np.concatenate(points)
        low, high = stacked.min(0), stacked.max(0)
        out[entity] = EntityGeometry(center=(low + high) / 2, half_extents=(high - low) / 2)
    return out
