"""The one policy protocol every CoMani policy implements (scripted expert, GraphPoint, baselines,
a policy served over a websocket).

A policy is reset with the active (sub)task and then asked for action chunks::

    policy.reset(instruction="Put the bowl on the plate.", graph=subtask)
    out = policy.infer(obs)        # {"actions": (H, 7) array, "progress": float (optional)}

It is the openpi shape (``infer(obs) -> {"actions": ...}`` plus ``reset()``), so it also works
over a wire; ``select_action`` (LeRobot's name) is provided by :class:`ChunkedPolicy` for callers
that want one action at a time.

Observation keys (numpy arrays; world frame unless noted; see ``comani.sim.state`` for axes):

=====================  ==========  ==========================================================
key                    shape       meaning
=====================  ==========  ==========================================================
``eef_pos``            (3,)        tool-centre-point position
``eef_quat``           (4,)        TCP orientation, wxyz
``gripper_opening``    (1,)        fingertip distance, metres
``joint_pos``          (7,)        arm joint angles
``object_poses``       (K, 7)      privileged: object poses (pos, wxyz), ``object_names`` order
``object_names``       (K,)        privileged: entity names for ``object_poses``
``knob_angle``         (1,)        privileged: stove knob hinge angle, rad
``actor_points``       (6, 3)      gripper keypoints (root, 2 finger bases, 2 tips, TCP), camera
``patient_points``     (32, 3)     points sampled on the patient, camera frame
``target_points``      (32, 3)     points on the target (zeros for rotate), camera frame
``scene_points``       (N, 3)      whole-scene point cloud, camera frame (DP3)
``rgb``                (H, W, 3)   uint8 image of the default camera
``depth``              (H, W)      metres
``cam_extrinsics``     (4, 4)      camera-to-world transform
``cam_intrinsics``     (3, 3)      pinhole intrinsics
=====================  ==========  ==========================================================

Only what a policy lists in :attr:`Policy.observation_keys` is guaranteed to be present: the
evaluator renders and perceives only what someone reads. The robot's own state
(:data:`PROPRIO_KEYS`) always comes. The simulator's truth about the scene
(:data:`PRIVILEGED_KEYS`: object poses, the knob's angle) comes only to a policy that lists it,
and a run whose policy does is marked privileged in its identity, its records and every table
(an oracle such as the scripted expert, never a perception result); an undeclared one is absent,
and reading it raises a ``KeyError`` that names the fix. A registered factory that lists
privileged keys declares the same ``observation_keys`` attribute (or a
``declarations_of``, see :func:`declarations`), so that the run knows before a worker builds
the policy.

A policy may also declare ``point_mode`` (optional; default ``"sample"``): how its
``patient_points`` / ``target_points`` are perceived. ``"sample"`` draws fresh visible points at
every call (GraphPoint); ``"track"`` keeps the same surface points on each entity for the whole
episode, moved rigidly with it (persistent correspondences, as Point Policy's tracker gives).
The evaluator perceives with that mode and records it in the run's identity; so that the run
knows it before a worker builds the policy, the registered factory (``make_policy``) declares
the same attribute, or a ``declarations_of(**factory_kwargs)`` that finds it out (the remote
policy asks its server; :func:`declarations`).

Actions are 7-vectors: absolute TCP target position (3, world), absolute orientation as an
axis-angle vector (3, world), and the gripper command in [-1, 1] (+1 closes).

**Batched policies** (optional; ``comani evaluate --envs-per-worker N``). A worker then steps N
environments, each playing its own episode, and asks the policy for all of them at once. A
policy that can answer a batch in one forward pass implements :class:`BatchPolicy`, keeping
one state per environment index ``env`` in ``range(N)``::

    policy.set_seed_env(env, seed)                  # optional, as set_seed: per episode
    policy.reset_env(env, instruction, graph)       # env's episode starts a (sub)task
    outs = policy.infer_batch([obs_a, obs_b], [0, 2])   # one output per observation, in order

``infer_batch`` gets the observations of the environments waiting for a chunk (every busy one:
an environment whose episode ended takes the worker's next episode, or idles when none is
left) with their indices, and returns one ``infer``-shaped output per observation. Its answer
for an environment must be what ``infer`` would answer after the same ``reset``/``set_seed``
calls on that environment alone: randomness comes from per-environment generators seeded by
``set_seed_env`` (the global RNGs are per episode only for per-environment calls, see below).
An exception from ``infer_batch`` fails every episode of that batch, as one from ``infer``
fails its episode. A policy without ``infer_batch`` needs nothing: the worker builds one
instance per environment and calls ``infer`` on each (so every policy works batched, with
no speed-up), running each call with its episode's own state of the global RNGs.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from comani.errors import CoManiError
from comani.tasks.registry import Subtask

ACTION_DIM = 7
#: How entity points are perceived (``comani.sim.perception.POINT_MODES``, which must agree).
POINT_MODES = ("sample", "track")
DEFAULT_POINT_MODE = "sample"

#: Per-camera RGB images, key -> view (``comani.sim.perception_spec.CAMERA_ALIASES``): the
#: front camera facing the robot and the wrist camera, the pair LIBERO and robomimic give image
#: policies (agentview + eye-in-hand). ``rgb`` is the reference (shoulder) camera's image.
VIEW_RGB_KEYS = {"front_rgb": "front", "wrist_rgb": "wrist"}
#: Every RGB image key a policy may read.
RGB_KEYS = frozenset({"rgb", *VIEW_RGB_KEYS})

#: The robot's own state: every policy gets it.
PROPRIO_KEYS = frozenset({"eef_pos", "eef_quat", "gripper_opening", "joint_pos"})
#: The simulator's truth about the scene: only for a policy that declares it (the run is then
#: marked privileged), since a policy reading it needs no perception at all.
PRIVILEGED_KEYS = frozenset({"object_poses", "object_names", "knob_angle"})
#: What the env reads off the simulator state at no cost (every observation carries it; the
#: evaluator hands a policy only its share, :func:`policy_view`).
STATE_KEYS = PROPRIO_KEYS | PRIVILEGED_KEYS


@runtime_checkable
class Policy(Protocol):
    """What the evaluator talks to."""

    #: Observation keys this policy reads (beyond the proprioceptive ones, which always come;
    #: privileged ones only when listed here).
    #: Optional, not part of the check: ``point_mode`` ("sample" or "track", see above).
    observation_keys: frozenset[str]

    def reset(self, instruction: str, graph: Subtask) -> None:
        """Start a new (sub)task: forget history, take the new language and entity roles."""

    def infer(self, obs: Mapping[str, Any]) -> dict[str, Any]:
        """Return ``{"actions": (H, 7) array}`` and optionally ``"progress"`` in [0, 1]."""


@runtime_checkable
class BatchPolicy(Policy, Protocol):
    """A policy that answers several environments in one call (``--envs-per-worker``); it keeps
    one state per environment index. Optional, not part of the check: ``set_seed_env``."""

    def reset_env(self, env: int, instruction: str, graph: Subtask) -> None:
        """Environment ``env``'s episode starts a new (sub)task (``reset`` for that env)."""

    def infer_batch(self, observations: Sequence[Mapping[str, Any]], envs: Sequence[int]
                    ) -> list[dict[str, Any]]:
        """One ``infer`` output per observation; ``envs[i]`` is the env ``observations[i]``
        comes from."""


def batch_interface_problem(policy: Any) -> str | None:
    """Why ``policy``, which has ``infer_batch``, cannot be run batched (None: it can)."""
    if not callable(getattr(policy, "reset_env", None)):
        return "has infer_batch but no reset_env(env, instruction, graph)"
    if callable(getattr(policy, "set_seed", None)) and not callable(
            getattr(policy, "set_seed_env", None)):
        return ("has infer_batch and set_seed but no set_seed_env(env, seed), so its "
                "environments could not be seeded per episode")
    return None


class PointModeError(CoManiError, ValueError):
    """A policy declares a point mode that perception does not have."""


@dataclass(frozen=True)
class Declarations:
    """What a policy declares that its run's identity records: how its entity points are
    perceived and which privileged keys it is handed."""

    point_mode: str = DEFAULT_POINT_MODE
    privileged: tuple[str, ...] = ()


def declarations(policy: Any, **factory_kwargs: Any) -> Declarations:
    """What a policy, or the factory that builds it, declares (``point_mode`` and
    ``observation_keys`` attributes; missing ones are the defaults).

    A factory whose policies learn theirs only once built (a remote policy asks its server)
    has a callable ``declarations_of(**factory_kwargs)`` instead, returning a mapping with
    those two names; the evaluator calls it with the run's factory arguments before any worker
    starts.
    """
    probe = getattr(policy, "declarations_of", None)
    if callable(probe):
        found = dict(probe(**factory_kwargs))
    else:
        found = {name: getattr(policy, name) for name in ("point_mode", "observation_keys")
                 if hasattr(policy, name)}
    mode = found.get("point_mode", DEFAULT_POINT_MODE)
    if mode not in POINT_MODES:
        raise PointModeError(f"point_mode {mode!r} of {type(policy).__name__} is not one of "
                             f"{', '.join(POINT_MODES)}")
    keys = found.get("observation_keys", ())
    if not isinstance(keys, (set, frozenset, list, tuple)):  # e.g. a class's property
        keys = ()
    return Declarations(str(mode), tuple(sorted(PRIVILEGED_KEYS & frozenset(keys))))


class PolicyObservation(dict):
    """The observation a policy is handed: reading a privileged key it did not declare names
    the fix instead of a bare ``KeyError``."""

    def __missing__(self, key: str) -> Any:
        if key in PRIVILEGED_KEYS:
            raise KeyError(f"{key!r} is privileged simulator state: list it in the policy's "
                           "observation_keys to receive it (the run is then marked privileged)")
        raise KeyError(key)


def policy_view(obs: Mapping[str, Any], keys: frozenset[str]) -> PolicyObservation:
    """``obs`` without the privileged keys that ``keys`` (the policy's declared observation
    keys) does not list, its arrays copied: some share memory with the states the checkers
    judge (the TCP pose), so a policy writing into them in place would rewrite the record."""
    return PolicyObservation((k, np.array(v) if isinstance(v, np.ndarray) else v)
                             for k, v in obs.items() if k not in PRIVILEGED_KEYS or k in keys)


def declared_point_mode(policy: Any) -> str:
    """The ``point_mode`` a built policy declares; ``"sample"`` when it says none."""
    return declarations(policy).point_mode


class PolicyOutputError(CoManiError, ValueError):
    """A policy returned something the evaluator cannot execute (NaN, wrong shape, ...)."""


def validate_output(out: Mapping[str, Any]) -> tuple[np.ndarray, float | None]:
    """Check a policy's answer; return the (H, 7) action chunk and the progress (or None)."""
    if not isinstance(out, Mapping) or "actions" not in out:
        raise PolicyOutputError("policy.infer must return a mapping with an 'actions' entry")
    actions = np.asarray(out["actions"], dtype=float)
    given = tuple(actions.shape)  # reported as returned, before a single action gains its H axis
    if actions.ndim == 1:
        actions = actions[None]
    if actions.ndim != 2 or actions.shape[1] != ACTION_DIM or actions.shape[0] == 0:
        raise PolicyOutputError(f"actions must have shape (H, {ACTION_DIM}), got {given}")
    if not np.all(np.isfinite(actions)):
        raise PolicyOutputError("actions contain NaN or inf")
    progress = out.get("progress")
    if progress is not None:
        progress = float(np.asarray(progress).reshape(-1)[0])
        if not np.isfinite(progress):
            raise PolicyOutputError("progress is NaN or inf")
    return actions, progress


class ChunkedPolicy:
    """Adds LeRobot-style ``select_action`` (one action per call) on top of ``infer``."""

    def __init__(self, policy: Policy, execute: int | None = None) -> None:
        self.policy = policy
        self.execute = execute
        self._queue: list[np.ndarray] = []
        self.last_progress: float | None = None

    def reset(self, instruction: str, graph: Subtask) -> None:
        self._queue.clear()
        self.policy.reset(instruction, graph)

    def select_action(self, obs: Mapping[str, Any]) -> np.ndarray:
        if not self._queue:
            actions, self.last_progress = validate_output(self.policy.infer(obs))
            self._queue = list(actions[: self.execute or len(actions)])
        return self._queue.pop(0)
