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

Two implementations of that one law: :class:`ReferenceController` writes it out in plain numpy
(one array operation per term, as the law reads), and :class:`OperationalSpaceController`, the
one the env runs, computes the very same floating-point operations in the same order at less
than half the cost: Python floats instead of 3-element arrays, views into ``MjData`` taken
once, the BLAS products and LAPACK factorisations called without numpy's wrappers, with the
reference's operand layouts (a layout picks the BLAS kernel, hence the bits), and on one BLAS
thread. Trajectories are bit-identical (``tests/test_step_exact.py``).
What is held per control step and what is read per substep is the law's, unchanged: nothing
more can be hoisted exactly, since every remaining per-substep term reads the substep's state
(``kp * (g - x)`` is not ``kp * g - kp * x`` in floating point).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from comani.sim.rotations import arctan2, rotvec_to_matrix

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


class ReferenceController:
    """Pose + gripper control of the Panda arm in the world frame, the law as written.

    The readable statement of the control law, kept as the reference that the fast
    :class:`OperationalSpaceController` must reproduce bit for bit (it is what ``env.step`` ran
    before the fast one existed; ``tests/test_step_exact.py`` steps both side by side).
    """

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
        self._init_args = dict(model=model, data=data, site=site, arm_dofs=arm_dofs,
                               arm_actuators=arm_actuators, finger_actuators=finger_actuators,
                               home_qpos=home_qpos, arm_qpos=arm_qpos, control=control)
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

    @classmethod
    def like(cls, other: ReferenceController) -> ReferenceController:
        """A controller of this class with ``other``'s configuration, goal and gripper state."""
        made = cls(**other._init_args)
        made.goal_pos, made.goal_rot = other.goal_pos.copy(), other.goal_rot.copy()
        made.grip_command, made.grip_target = other.grip_command, other.grip_target
        return made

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


def _as_slice(indices: np.ndarray) -> slice | np.ndarray:
    """``indices`` as a slice when they are a contiguous ascending run (a view, no gather)."""
    indices = np.asarray(indices)
    if indices.ndim == 1 and len(indices) and np.array_equal(
            indices, np.arange(indices[0], indices[0] + len(indices))):
        return slice(int(indices[0]), int(indices[0]) + len(indices))
    return indices


def _blas_single_thread() -> tuple[Callable[[], Any], Callable[[Any], None]]:
    """(limit, restore): run the BLAS/LAPACK calls of one refresh on one thread.

    numpy's OpenBLAS takes its threaded LU for any matrix size: the 7x7 inverse then costs 2-8x
    a single-threaded one, and on a loaded machine a median refresh took 10 ms instead of
    0.6 ms, the worker thread waiting for a core and then spinning on it. Sizes this small
    compute the same bits on one thread (tests/test_step_exact.py compares with the reference
    controller, which keeps numpy's threads).
    """
    try:
        from threadpoolctl import ThreadpoolController

        blas = ThreadpoolController().select(user_api="blas").lib_controllers
    except Exception:  # no threadpoolctl, or a BLAS it cannot drive: leave threads alone
        blas = []
    numpy_dir = Path(np.__file__).resolve().parent.parent
    own = [lib for lib in blas if Path(lib.filepath).resolve().is_relative_to(numpy_dir)
           and "numpy" in Path(lib.filepath).parent.name]
    libraries = own or blas

    def limit() -> list[int]:
        before = [lib.get_num_threads() for lib in libraries]
        for lib, threads in zip(libraries, before, strict=True):
            if threads != 1:
                lib.set_num_threads(1)
        return before

    def restore(before: list[int]) -> None:
        for lib, threads in zip(libraries, before, strict=True):
            if threads != 1:
                lib.set_num_threads(threads)

    return limit, restore


_BLAS_LIMITS: tuple[Callable[[], Any], Callable[[Any], None]] | None = None


try:  # numpy's LAPACK gufuncs, as np.linalg.inv / svd call them, minus the argument checks
    from numpy.linalg import _umath_linalg
    from numpy.linalg.linalg import (
        _raise_linalgerror_singular,
        _raise_linalgerror_svd_nonconvergence,
        get_linalg_error_extobj,
    )

    _INV_ERRORS = get_linalg_error_extobj(_raise_linalgerror_singular)
    _SVD_ERRORS = get_linalg_error_extobj(_raise_linalgerror_svd_nonconvergence)

    def _inv(a: np.ndarray) -> np.ndarray:
        return _umath_linalg.inv(a, signature="d->d", extobj=_INV_ERRORS)

    def _svd(a: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``np.linalg.svd(a, full_matrices=False)`` of a real matrix with rows >= columns."""
        return _umath_linalg.svd_n_s(a, signature="d->ddd", extobj=_SVD_ERRORS)

    _inv(np.eye(2)), _svd(np.eye(2))
except (ImportError, AttributeError, TypeError):  # another numpy: its public functions
    _inv = np.linalg.inv

    def _svd(a: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return np.linalg.svd(a, full_matrices=False)

try:  # np.clip's ufunc (np.clip(a, lo, hi, out=o) calls it after its argument checks)
    from numpy.core.umath import clip as _clip
except ImportError:
    _clip = np.clip


def _pinv(a: np.ndarray, rcond: float = 1e-6) -> np.ndarray:
    """``np.linalg.pinv(a, rcond)`` of a real square matrix: the same LAPACK call and the same
    floating-point operations in the same order (so the same bits), without its wrapper."""
    u, s, vt = _svd(a)
    values = s.tolist()
    cutoff = rcond * max(values)
    s = np.array([1.0 / value if value > cutoff else 0.0 for value in values])
    return vt.T.dot(s[..., np.newaxis] * u.T)


class OperationalSpaceController(ReferenceController):
    """The env's controller: :class:`ReferenceController`'s law, operation for operation, at
    less than half its cost (bit-identical trajectories, ``tests/test_step_exact.py``)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        data = self.data
        # views into MjData, taken once: its arrays never move for the data's lifetime
        self._qpos, self._qvel, self._ctrl = data.qpos, data.qvel, data.ctrl
        self._bias = data.qfrc_bias
        self._site_xpos = data.site_xpos[self.site]
        self._site_xmat_t = data.site_xmat[self.site].reshape(3, 3).T
        self._dofs = _as_slice(self.arm_dofs)  # a view where values are only read
        self._arm_qpos = _as_slice(self.arm_qpos)
        arm_ctrl = _as_slice(self.arm_actuators)  # torques clipped straight into ctrl
        self._arm_ctrl = self._ctrl[arm_ctrl] if isinstance(arm_ctrl, slice) else None
        self._finger_left, self._finger_right = (int(i) for i in self.finger_actuators)
        self._home = self.home_joints.tolist()
        self._seven = len(self._home) == 7
        self._gains = (float(self.kp), float(self.kd), float(self.kn), float(self.dn))

    def _refresh_dynamics(self) -> None:
        """:meth:`ReferenceController._refresh_dynamics`, same operations, on one BLAS thread."""
        global _BLAS_LIMITS
        if _BLAS_LIMITS is None:
            _BLAS_LIMITS = _blas_single_thread()
        limit, restore = _BLAS_LIMITS
        model, data, dofs = self.model, self.data, self._dofs
        before = limit()
        try:
            mujoco.mj_jacSite(model, data, self._jacp, self._jacr, self.site)
            mujoco.mj_fullM(model, self._mass, data.qM)
            if isinstance(dofs, slice):
                # the reference's layouts too, as they pick the BLAS kernel: np.ix_ gathers
                # C-ordered, vstack of column gathers is Fortran-ordered
                mass = self._mass[dofs, dofs].copy()
                jac = np.empty((6, dofs.stop - dofs.start), order="F")
                jac[:3] = self._jacp[:, dofs]
                jac[3:] = self._jacr[:, dofs]
            else:
                mass = self._mass[np.ix_(dofs, dofs)]
                jac = np.vstack([self._jacp[:, dofs], self._jacr[:, dofs]])
            # a.dot(b) is the BLAS call of a @ b, for every layout here, at half the overhead
            mass_inv = _inv(mass)
            jac_t = jac.T
            lam_inv = jac.dot(mass_inv).dot(jac_t)
            lambda_pos = _pinv(lam_inv[:3, :3])
            lambda_ori = _pinv(lam_inv[3:, 3:])
            jbar = mass_inv.dot(jac_t).dot(_pinv(lam_inv))
            nullspace = np.eye(len(mass)) - jbar.dot(jac)
            self.jac = jac
            self.map_pos = jac[:3].T.dot(lambda_pos)
            self.map_ori = jac[3:].T.dot(lambda_ori)
            self.map_posture = nullspace.T.dot(mass)
        finally:
            restore(before)

    def apply(self) -> None:
        """:meth:`ReferenceController.apply`: the same floating-point operations in the same
        order, the small vectors as Python floats; numpy (BLAS) only for the matrix products,
        with the reference's operand layouts (``a.dot(b)`` is the same BLAS call as ``a @ b``)."""
        kp, kd, kn, dn = self._gains
        qvel = self._qvel[self.arm_dofs]  # a fresh gathered copy, as the reference's
        t0, t1, t2, t3, t4, t5 = self.jac.dot(qvel).tolist()
        x0, x1, x2 = self._site_xpos.tolist()
        g0, g1, g2 = self.goal_pos.tolist()
        pos_term = np.array((kp * (g0 - x0) - kd * t0, kp * (g1 - x1) - kd * t1,
                             kp * (g2 - x2) - kd * t2))

        # orientation_error(), inlined: the exact rotation vector from the site to the goal
        quat = self._quat
        mujoco.mju_mat2Quat(quat, self.goal_rot.dot(self._site_xmat_t).reshape(-1))
        w, q1, q2, q3 = quat.tolist()
        if w < 0:
            w, q1, q2, q3 = -w, -q1, -q2, -q3
        sin_half = math.sqrt(q1 ** 2 + q2 ** 2 + q3 ** 2)  # ** is pow(), as numpy's scalar **
        if sin_half < 1e-9:
            e0 = e1 = e2 = 0.0
        else:
            scale = 2.0 * arctan2(sin_half, w) / sin_half  # numpy's arctan2, bit for bit
            e0, e1, e2 = q1 * scale, q2 * scale, q3 * scale
        ori_term = np.array((kp * e0 - kd * t3, kp * e1 - kd * t4, kp * e2 - kd * t5))

        if self._seven:  # the Panda: unrolled, as a loop costs twice as much
            h0, h1, h2, h3, h4, h5, h6 = self._home
            j0, j1, j2, j3, j4, j5, j6 = self._qpos[self._arm_qpos].tolist()
            v0, v1, v2, v3, v4, v5, v6 = qvel.tolist()
            posture = np.array((
                kn * (h0 - j0) - dn * v0, kn * (h1 - j1) - dn * v1, kn * (h2 - j2) - dn * v2,
                kn * (h3 - j3) - dn * v3, kn * (h4 - j4) - dn * v4, kn * (h5 - j5) - dn * v5,
                kn * (h6 - j6) - dn * v6))
        else:
            posture = np.array([kn * (home - j) - dn * v for home, j, v in zip(
                self._home, self._qpos[self._arm_qpos].tolist(), qvel.tolist(), strict=True)])
        tau = (self.map_pos.dot(pos_term) + self.map_ori.dot(ori_term)
               + self.map_posture.dot(posture) + self._bias[self._dofs])
        if self._arm_ctrl is not None:
            _clip(tau, self.torque_low, self.torque_high, out=self._arm_ctrl)
        else:
            self._ctrl[self.arm_actuators] = np.clip(tau, self.torque_low, self.torque_high)

        if self.grip_target != 0.0:
            step = GRIP_SPEED if self.grip_target > 0 else -GRIP_SPEED
            self.grip_command = min(1.0, max(-1.0, self.grip_command + step))
        half = 0.02 * (1.0 - self.grip_command)  # each finger's set point, 0 (closed) .. 0.04
        ctrl = self._ctrl
        ctrl[self._finger_left] = half
        ctrl[self._finger_right] = -half
