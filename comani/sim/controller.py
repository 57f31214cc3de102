"""A lean operational-space (OSC pose) controller for the Panda, run at every physics substep.

It implements the same control law, gains and action semantics as robosuite's ``OSC_POSE`` arm
controller and ``GRIP`` gripper controller (whose configuration we load), but with a handful of
numpy operations per substep instead of robosuite's generic machinery, which costs ~0.5 ms per
substep (3-4x the physics).

Control law (Khatib 1987), with the TCP (grip site) as the operational point::

    F   = Λ_pos (kp e_pos - kd v),   Τ = Λ_ori (kp e_ori - kd ω)      (position/orientation
    tau = J_posᵀ F + J_oriᵀ Τ + bias + Nᵀ M (kn (q0 - q) - dn q̇)        decoupled)

with one deliberate difference: ``e_ori`` is the exact rotation vector, not robosuite's
sin(angle)-weighted one (see :func:`orientation_error`).

where ``bias`` is gravity + Coriolis (``qfrc_bias``), ``N = I - Jᵀ J̄ᵀ`` the dynamically consistent
null-space projector that keeps the arm near its home posture. Λ and N depend on the
configuration only and are refreshed at every control step (50 ms), which is indistinguishable
from per-substep refresh at these speeds (J is held too); the errors and velocities are read
every substep.

Gripper: a command g in [-1, 1] (+1 closes) moves an internal set point by ``GRIP_SPEED`` per
substep in the sign of g (robosuite's GRIP semantics), which drives the two position actuators.
"""

from __future__ import annotations

import mujoco
import numpy as np

from comani.sim.rotations import rotvec_to_matrix

#: robosuite's OSC_POSE defaults (controllers/config/robots/default_panda.json).
KP = 150.0
DAMPING_RATIO = 1.0
NULLSPACE_KP = 10.0
#: Delta-action scaling: an input of 1 moves 5 cm / 0.5 rad per control step.
DELTA_POS_SCALE = 0.05
DELTA_ROT_SCALE = 0.5
#: Gripper set-point change per physics substep (robosuite's Panda gripper speed).
GRIP_SPEED = 0.01


def orientation_error(desired: np.ndarray, current: np.ndarray,
                      out_quat: np.ndarray | None = None) -> np.ndarray:
    """World-frame rotation vector (axis * angle, angle <= pi) from ``current`` to ``desired``.

    robosuite uses sin(angle) * axis (the half-sum of column cross products), which fades to
    zero as the error approaches 180°: a command to turn the wrist half a turn then barely
    moves. The exact logarithm keeps pulling at any angle and equals it for small errors.
    """
    quat = np.empty(4) if out_quat is None else out_quat
    mujoco.mju_mat2Quat(quat, (desired @ current.T).reshape(-1))
    if quat[0] < 0:
        quat *= -1.0
    sin_half = float(np.sqrt(quat[1] ** 2 + quat[2] ** 2 + quat[3] ** 2))
    if sin_half < 1e-9:
        return np.zeros(3)
    return quat[1:] * (2.0 * np.arctan2(sin_half, quat[0]) / sin_half)


class OperationalSpaceController:
    """Pose + gripper control of the Panda arm in the world frame."""

    def __init__(
        self,
        model: mujoco.MjModel,
        data: mujoco.MjData,
        site: int,
        arm_dofs: np.ndarray,
        arm_actuators: np.ndarray,
        finger_actuators: np.ndarray,
        home_qpos: np.ndarray,
        arm_qpos: np.ndarray,
        control: str = "absolute",
    ) -> None:
        if control not in ("absolute", "delta"):
            raise ValueError(f"control must be 'absolute' or 'delta', got {control!r}")
        self.model, self.data, self.site = model, data, site
        self.arm_dofs = np.asarray(arm_dofs)
        self.arm_qpos = np.asarray(arm_qpos)
        self.arm_actuators = np.asarray(arm_actuators)
        self.finger_actuators = np.asarray(finger_actuators)
        self.home_joints = np.asarray(home_qpos)[self.arm_qpos].copy()
        self.control = control
        self.kp = KP
        self.kd = 2.0 * np.sqrt(KP) * DAMPING_RATIO
        self.kn = NULLSPACE_KP
        self.dn = 2.0 * np.sqrt(NULLSPACE_KP)
        self.torque_low = model.actuator_ctrlrange[self.arm_actuators, 0].copy()
        self.torque_high = model.actuator_ctrlrange[self.arm_actuators, 1].copy()
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))
        self._mass = np.zeros((model.nv, model.nv))
        self._quat = np.zeros(4)
        self.goal_pos = np.zeros(3)
        self.goal_rot = np.eye(3)
        self.grip_command = 0.0  # the integrated set point, -1 open .. +1 closed
        self.grip_target = -1.0  # the last commanded direction

    # ------------------------------------------------------------------ goals
    def site_pose(self) -> tuple[np.ndarray, np.ndarray]:
        return self.data.site_xpos[self.site].copy(), self.data.site_xmat[self.site].reshape(3, 3)

    def hold(self, grip_command: float) -> None:
        """Make the current pose the goal (after a reset or a restored state)."""
        self.goal_pos, rot = self.site_pose()
        self.goal_rot = rot.copy()
        self.grip_command = float(np.clip(grip_command, -1.0, 1.0))
        self.grip_target = self.grip_command

    def set_action(self, action: np.ndarray) -> None:
        """Take a 7-vector in the grip-site frame: absolute pose, or a scaled delta."""
        if self.control == "absolute":
            self.goal_pos = np.asarray(action[:3], dtype=float).copy()
            self.goal_rot = rotvec_to_matrix(action[3:6])
        else:
            pos, rot = self.site_pose()
            delta = np.clip(action[:6], -1.0, 1.0)
            self.goal_pos = pos + DELTA_POS_SCALE * delta[:3]
            self.goal_rot = rotvec_to_matrix(DELTA_ROT_SCALE * delta[3:6]) @ rot
        self.grip_target = float(action[6])
        self._refresh_dynamics()

    def _refresh_dynamics(self) -> None:
        """Everything that depends on the configuration only: J, Λ, the null-space projector.

        Folded into three matrices so a substep costs a few matrix-vector products:
        ``tau = A_pos (kp e_pos - kd v) + A_ori (kp e_ori - kd ω) + P (kn (q0 - q) - dn q̇)``.
        """
        model, data, dofs = self.model, self.data, self.arm_dofs
        mujoco.mj_jacSite(model, data, self._jacp, self._jacr, self.site)
        mujoco.mj_fullM(model, self._mass, data.qM)
        mass = self._mass[np.ix_(dofs, dofs)]
        mass_inv = np.linalg.inv(mass)
        jac = np.vstack([self._jacp[:, dofs], self._jacr[:, dofs]])
        lam_inv = jac @ mass_inv @ jac.T
        lambda_pos = np.linalg.pinv(lam_inv[:3, :3], rcond=1e-6)
        lambda_ori = np.linalg.pinv(lam_inv[3:, 3:], rcond=1e-6)
        jbar = mass_inv @ jac.T @ np.linalg.pinv(lam_inv, rcond=1e-6)
        nullspace = np.eye(len(dofs)) - jbar @ jac
        self.jac = jac
        self.map_pos = jac[:3].T @ lambda_pos
        self.map_ori = jac[3:].T @ lambda_ori
        self.map_posture = nullspace.T @ mass

    # ------------------------------------------------------------------ per substep
    def apply(self) -> None:
        """Write arm torques and finger set points into ``data.ctrl`` (call after mj_step1)."""
        data = self.data
        qvel = data.qvel[self.arm_dofs]
        twist = self.jac @ qvel
        pos_term = self.kp * (self.goal_pos - data.site_xpos[self.site]) - self.kd * twist[:3]
        ori_error = orientation_error(
            self.goal_rot, data.site_xmat[self.site].reshape(3, 3), self._quat
        )
        ori_term = self.kp * ori_error - self.kd * twist[3:]
        posture = self.kn * (self.home_joints - data.qpos[self.arm_qpos]) - self.dn * qvel
        tau = (
            self.map_pos @ pos_term + self.map_ori @ ori_term + self.map_posture @ posture
            + data.qfrc_bias[self.arm_dofs]
        )
        data.ctrl[self.arm_actuators] = np.clip(tau, self.torque_low, self.torque_high)

        if self.grip_target != 0.0:
            step = GRIP_SPEED if self.grip_target > 0 else -GRIP_SPEED
            self.grip_command = min(1.0, max(-1.0, self.grip_command + step))
        half = 0.02 * (1.0 - self.grip_command)  # each finger's set point, 0 (closed) .. 0.04
        data.ctrl[self.finger_actuators[0]] = half
        data.ctrl[self.finger_actuators[1]] = -half
