"""The fast control step changes no physics: trajectories are bit-identical to the reference path.

``env.step`` runs the operational-space controller at every one of its 25 physics substeps, in a
form tuned for speed (``comani.sim.controller.OperationalSpaceController``), and its first
substep reuses the end-of-step ``mj_forward`` instead of calling ``mj_step1``. Checks that the
tuned step computes exactly what the step before the tuning computed:

* in-process: the same fixed action sequence, from the same initial state, through the fast
  controller and through :class:`~comani.sim.controller.ReferenceController` (the law written
  out per substep in plain numpy, the code env.step ran before it was tuned) with ``mj_step1``
  at every substep, gives equal ``qpos``/``qvel`` bytes at every control step, and equal world
  states; a one-ulp change of a gain is caught;
* against a recording: per-step digests of ``qpos``/``qvel`` and of the world state written by
  the code *before* the tuning (commit 0b1b2b0, ``tests/data/step_trajectory.json``). Bits
  depend on the BLAS kernel and MuJoCo build, so this one runs only where the recording's
  fingerprint matches;
* contacts and pinches against the Python loops they replaced, at every step; the helpers the
  fast controller calls instead of numpy's public functions against those functions.

``python tests/test_step_exact.py --record`` rewrites the recording; do that only when a physics
change is intended (and say so in the commit).
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.sim

FIXTURE = Path(__file__).resolve().parent / "data" / "step_trajectory.json"
#: (suite, paper index of the task, initial state) of the recorded episodes.
SCENE = ("mod", 0, 0)


def _rotz(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rotx(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def absolute_actions(pos0: np.ndarray, rot0: np.ndarray) -> list[np.ndarray]:
    """62 absolute actions: hold (zero orientation error), reach over the wine bottle turning,
    go down open, close on it (contacts, a pinch), lift, then press on the table opening and
    turning ~170° (the large-angle branch of the orientation error)."""
    from comani.sim.rotations import matrix_to_rotvec

    rng = np.random.default_rng(21)
    bottle = np.array([-0.225, -0.138])
    actions = []

    def add(xy, z, rot, grip, jitter=0.0):
        pos = np.array([*xy, z]) + jitter * rng.standard_normal(3)
        actions.append(np.concatenate([pos, matrix_to_rotvec(rot), [grip]]))

    for _ in range(3):
        add(pos0[:2], pos0[2], rot0, -1.0)
    for i in range(12):
        add(bottle, 1.0, _rotz(0.5) @ _rotx(0.2 * (i < 6)) @ rot0, -1.0, jitter=0.002 * (i % 3))
    for _ in range(12):
        add(bottle, Z_GRASP, _rotz(0.5) @ rot0, -1.0)
    for _ in range(10):
        add(bottle, Z_GRASP, _rotz(0.5) @ rot0, 1.0)
    for _ in range(10):
        add(bottle, Z_GRASP + 0.1, _rotz(0.5) @ rot0, 1.0, jitter=0.001)
    for i in range(15):
        add((-0.1, 0.1), 0.77, _rotz(0.5 + 0.2 * i) @ rot0, -1.0 if i > 4 else 0.0)
    return actions


Z_GRASP = 0.85


def delta_actions() -> list[np.ndarray]:
    """30 delta actions, some outside [-1, 1] (clipped), grip commands of both signs and 0."""
    rng = np.random.default_rng(7)
    actions = rng.uniform(-1.3, 1.3, size=(30, 7))
    actions[:, 2] -= 0.4  # mostly downwards, towards contacts
    actions[::4, 6] = 0.0
    return list(actions)


def run_sequence(env, actions, every_step1: bool = False) -> list[dict]:
    """Step ``actions`` from the recorded scene; per step the state's bits and world state.

    ``every_step1``: call ``mj_step1`` at the first substep too (as the step before the tuning
    did), by making the env forget which state its last ``mj_forward`` saw."""
    from comani.tasks import parse_task_list

    suite, paper_index, init = SCENE
    task = parse_task_list(str(paper_index), suite)[0]
    env.reset(task, init)
    if callable(actions):
        actions = actions(*env.tcp_pose())
    out = []
    for action in actions:
        if every_step1:
            env._forwarded = None
        _, info = env.step(action)
        out.append({"qpos": env.data.qpos.copy(), "qvel": env.data.qvel.copy(),
                    "world": info["world"]})
    return out


def digest(step: dict) -> str:
    return hashlib.sha256(step["qpos"].tobytes() + step["qvel"].tobytes()).hexdigest()[:16]


def world_digest(step: dict) -> str:
    """Of everything a checker sees: poses, knob, TCP, opening, contacts, pinches."""
    text = json.dumps(step["world"].to_dict(), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def fingerprint() -> dict:
    """What the bits of a trajectory depend on besides CoMani's code."""
    import mujoco
    from threadpoolctl import threadpool_info

    numpy_dir = str(Path(np.__file__).resolve().parent.parent)
    blas = sorted({f"{i.get('internal_api')} {i.get('version')} {i.get('architecture')}"
                   for i in threadpool_info() if i.get("user_api") == "blas"
                   and str(Path(i["filepath"]).resolve()).startswith(numpy_dir)
                   and "numpy" in Path(i["filepath"]).parent.name})
    return {"mujoco": mujoco.__version__, "numpy": np.__version__, "numpy_blas": blas}


def _envs():
    from comani.sim.env import CoManiEnv

    return {"absolute": CoManiEnv(SCENE[0], control="absolute"),
            "delta": CoManiEnv(SCENE[0], control="delta")}


SEQUENCES = {"absolute": absolute_actions, "delta": delta_actions()}


@pytest.fixture(scope="module")
def envs():
    built = _envs()
    yield built
    for env in built.values():
        env.close()


def _use_reference(env) -> None:
    from comani.sim.controller import ReferenceController

    env.controller = ReferenceController.like(env.controller)


def _first_difference(fast: list[dict], reference: list[dict]) -> str | None:
    for i, (a, b) in enumerate(zip(fast, reference, strict=True)):
        for key in ("qpos", "qvel"):
            if a[key].tobytes() != b[key].tobytes():  # bytes: -0.0 is not 0.0 here
                worst = float(np.max(np.abs(a[key] - b[key])))
                return f"step {i}: {key} differs (max |diff| {worst:.3g})"
        if a["world"].to_dict() != b["world"].to_dict():
            return f"step {i}: world states differ"
    return None


@pytest.mark.parametrize("control", ["absolute", "delta"])
def test_fast_step_is_bit_identical_to_the_reference_controller(envs, control):
    env = envs[control]
    fast_controller = env.controller
    fast = run_sequence(env, SEQUENCES[control])
    try:
        _use_reference(env)
        reference = run_sequence(env, SEQUENCES[control], every_step1=True)
    finally:
        env.controller = fast_controller
    assert _first_difference(fast, reference) is None, _first_difference(fast, reference)
    # the sequence is no trivial one: the arm moved, and it touched something
    assert not np.array_equal(fast[0]["qpos"], fast[-1]["qpos"])
    if control == "absolute":
        assert any(any("gripper" in pair for pair in s["world"].contacts) for s in fast)
        assert any(s["world"].pinched for s in fast)


def _legacy_touching(env) -> np.ndarray:
    """The contacts within 0.1 mm, selected as the code before the tuning did."""
    ncon = env.data.ncon
    return env.data.contact.geom[:ncon][env.data.contact.dist[:ncon] <= 1e-4]


def _legacy_contacts(env, geoms: np.ndarray) -> frozenset[tuple[str, str]]:
    """CoManiEnv.contacts as it was before the step was tuned (a loop over contacts)."""
    from comani.sim.env import _CONTACT_OWNERS
    from comani.sim.model_index import OWNER_LABELS

    owners = env.index.geom_owner[geoms]
    pairs = set()
    for a, b in owners:
        if a != b and a in _CONTACT_OWNERS and b in _CONTACT_OWNERS:
            pairs.add(tuple(sorted((OWNER_LABELS[a], OWNER_LABELS[b]))))
    return frozenset(pairs)


def _legacy_pinched(env, geoms: np.ndarray) -> frozenset[str]:
    """CoManiEnv.pinched as it was before the step was tuned."""
    from comani.sim.env import _CONTACT_OWNERS
    from comani.sim.model_index import GRIPPER, OWNER_LABELS

    sides: dict[str, set[int]] = {}
    for pair in geoms:
        for finger_geom, other in (pair, pair[::-1]):
            side = env._finger_side[finger_geom]
            owner = env.index.geom_owner[other]
            if side >= 0 and owner in _CONTACT_OWNERS and env._finger_side[other] < 0:
                sides.setdefault(OWNER_LABELS[owner], set()).add(int(side))
    return frozenset(label for label, touched in sides.items()
                     if len(touched) == 2 and label != GRIPPER)


def test_contacts_and_pinches_match_the_loop_they_replace(envs):
    from comani.tasks import parse_task_list

    env = envs["absolute"]
    env.reset(parse_task_list(str(SCENE[1]), SCENE[0])[0], SCENE[2])
    seen_contacts, seen_pinches = set(), set()
    for action in absolute_actions(*env.tcp_pose()):
        _, info = env.step(action)
        world, touching = info["world"], _legacy_touching(env)
        assert np.array_equal(env._touching_geoms(), touching)
        assert world.contacts == _legacy_contacts(env, touching) == env.contacts()
        assert world.pinched == _legacy_pinched(env, touching) == env.pinched()
        seen_contacts |= world.contacts
        seen_pinches |= world.pinched
    assert len(seen_contacts) >= 8 and seen_pinches  # the sequence exercises both
    # and any geom pairs at all: self-contacts, finger on finger, unreported owners, pinches
    rng = np.random.default_rng(3)
    fingers = np.flatnonzero(env._finger_side >= 0)
    for _ in range(300):
        geoms = rng.integers(0, env.model.ngeom, size=(int(rng.integers(1, 30)), 2))
        geoms[rng.random(len(geoms)) < 0.4, 0] = rng.choice(fingers)
        geoms[rng.random(len(geoms)) < 0.1, 1] = geoms[0, 0]
        geoms = geoms.astype(np.int32)
        assert env.contacts(geoms) == _legacy_contacts(env, geoms)
        assert env.pinched(geoms) == _legacy_pinched(env, geoms)


def test_the_comparison_can_fail(envs):
    """A one-ulp change of one gain in the reference is caught (the check is no tautology)."""
    env = envs["absolute"]
    fast_controller = env.controller
    fast = run_sequence(env, SEQUENCES["absolute"])
    try:
        _use_reference(env)
        env.controller.kd = np.nextafter(env.controller.kd, np.inf)
        perturbed = run_sequence(env, SEQUENCES["absolute"], every_step1=True)
    finally:
        env.controller = fast_controller
    assert _first_difference(fast, perturbed) is not None


def test_the_fast_helpers_equal_numpys_functions_bit_for_bit():
    """What the fast controller calls instead of numpy's public functions gives their bits."""
    from comani.sim.controller import _inv, _pinv
    from comani.sim.rotations import arctan2, norm

    rng = np.random.default_rng(5)
    for _ in range(300):
        vector = rng.standard_normal(7) * rng.choice([1e-9, 1.0, 1e6])
        assert norm(vector) == float(np.linalg.norm(vector))
        assert norm(vector[1:4]) == float(np.linalg.norm(vector[1:4]))  # a view
        y, x = abs(vector[0]), vector[1]
        assert arctan2(y, x) == float(np.arctan2(y, x))
        for n in (3, 6, 7):
            a = rng.standard_normal((n, n))
            spd = a @ a.T
            if n == 6:  # rank 5: the cut-off matters
                u, singular, _ = np.linalg.svd(spd)
                spd = spd - singular[-1] * np.outer(u[:, -1], u[:, -1])
            block = spd[:3, :3]  # a non-contiguous view, as the refresh passes
            for matrix in (spd, block):
                assert _pinv(matrix).tobytes() == np.linalg.pinv(matrix, rcond=1e-6).tobytes()
            full = a @ a.T + np.eye(n)
            assert _inv(full).tobytes() == np.linalg.inv(full).tobytes()


def test_trajectories_match_the_recording_of_the_code_before_tuning(envs):
    recorded = json.loads(FIXTURE.read_text())
    if recorded["fingerprint"] != fingerprint():
        pytest.skip(f"recorded with {recorded['fingerprint']}, this machine has {fingerprint()}"
                    " (bits differ across BLAS kernels and MuJoCo builds)")
    for control, steps in recorded["steps"].items():
        run = run_sequence(envs[control], SEQUENCES[control])
        assert [digest(s) for s in run] == steps["digests"], control
        assert [world_digest(s) for s in run] == steps["world_digests"], control
        assert run[-1]["world"].to_dict() == steps["last_world"], control


def record() -> None:
    envs = _envs()
    steps = {}
    for control, env in envs.items():
        run = run_sequence(env, SEQUENCES[control])
        steps[control] = {"digests": [digest(s) for s in run],
                          "world_digests": [world_digest(s) for s in run],
                          "last_world": run[-1]["world"].to_dict()}
        env.close()
    FIXTURE.parent.mkdir(exist_ok=True)
    FIXTURE.write_text(json.dumps({"fingerprint": fingerprint(), "scene": list(SCENE),
                                   "steps": steps}, indent=1) + "\n")
    print(f"wrote {FIXTURE}")


if __name__ == "__main__":
    if sys.argv[1:] == ["--record"]:
        import comani  # noqa: F401  (headless GL default)

        record()
    else:
        sys.exit("usage: python tests/test_step_exact.py --record")
