"""What a policy sees is pinned to :data:`PERCEPTION_VERSION`: the cameras, lights, materials,
textures and perception defaults behind every stored point and image.

Run identity, datasets and checkpoints name the perception version, and the evaluator refuses a
model trained on another version's points; all of that is only as good as the version number.
A change to a camera's pose or field of view, a light, a colour or a perception default that
leaves the version alone would let a resume append episodes that saw something else, and let a
model be evaluated on observations it was never trained on, with every guard satisfied. So the
fingerprint of those settings is recorded per version (``tests/data/observation_pins.json``),
and a change without a bump fails here with the fix.

    python tests/test_observation_pins.py --record    # after bumping PERCEPTION_VERSION
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
PINS = ROOT / "tests" / "data" / "observation_pins.json"
#: Model arrays that decide what the cameras see (poses, optics, light, colour, texture).
RENDER_ARRAYS = ("cam_pos", "cam_quat", "cam_fovy", "cam_bodyid", "cam_mode", "light_pos",
                 "light_dir", "light_diffuse", "light_ambient", "light_specular",
                 "light_castshadow", "mat_rgba", "mat_texid", "mat_reflectance", "geom_rgba",
                 "geom_matid", "tex_data", "tex_height", "tex_width")


def _array_digest(array: np.ndarray) -> str:
    array = np.asarray(array)
    if array.dtype.kind == "f":  # bits of a compiled float may differ in the last place
        array = np.round(array.astype(np.float64), 6)
    return hashlib.sha256(np.ascontiguousarray(array).tobytes()).hexdigest()[:16]


def _plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {"type": type(value).__name__,
                **{f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)
                   if not f.name.startswith("_")}}
    if isinstance(value, tuple | list):
        return [_plain(v) for v in value]
    if isinstance(value, float | int | str | bool) or value is None:
        return value
    return type(value).__name__


def observation_settings(env: Any) -> dict[str, Any]:
    """The settings the fingerprint covers, readable (what changed shows in a diff)."""
    from comani.sim import perception as perception_module
    from comani.sim.perception_spec import CAMERA_ALIASES, DEFAULT_SPEC, parse_perception

    model = env.model
    perception = perception_module.perception_from_spec(parse_perception(DEFAULT_SPEC))
    defaults = {f.name: _plain(getattr(perception, f.name))
                for f in dataclasses.fields(perception)
                if not f.name.startswith("_") and f.name not in ("rng", "status", "visibility")}
    constants = {name: getattr(perception_module, name) for name in (
        "POINTS_PER_ENTITY", "SCENE_POINTS", "MIN_VISIBLE_PIXELS", "POLICY_CALL_STRIDE",
        "VISIBILITY_DEPTH_TOLERANCE")}
    import mujoco

    cameras = {alias: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
               for alias, name in CAMERA_ALIASES.items()}
    return {"image_size": int(env.image_size), "cameras": cameras,
            "perception_defaults": defaults, "perception_constants": constants,
            "model_arrays": {name: _array_digest(getattr(model, name)) for name in RENDER_ARRAYS}}


def fingerprint(settings: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:16]


def _current() -> tuple[int, dict[str, Any]]:
    from comani.sim.env import make_env
    from comani.sim.perception_spec import PERCEPTION_VERSION

    with make_env("mod") as env:
        return PERCEPTION_VERSION, observation_settings(env)


@pytest.fixture(scope="module")
def current() -> tuple[int, dict[str, Any]]:
    pytest.importorskip("mujoco")
    return _current()


@pytest.mark.sim
def test_what_policies_see_is_what_the_perception_version_pins(current) -> None:
    version, settings = current
    pins = json.loads(PINS.read_text())
    pinned = pins.get(str(version))
    assert pinned is not None, (f"PERCEPTION_VERSION {version} has no pin: record it with "
                                "`python tests/test_observation_pins.py --record`")
    changed = sorted(key for key in set(settings) | set(pinned["settings"])
                     if settings.get(key) != pinned["settings"].get(key))
    assert fingerprint(settings) == pinned["fingerprint"], (
        f"what policies see changed ({', '.join(changed)}) but PERCEPTION_VERSION is still "
        f"{version}: every stored point and image, and every run resumed across the change, "
        "would mix two observations. Bump PERCEPTION_VERSION in comani/sim/perception_spec.py "
        "and record the new pin (`python tests/test_observation_pins.py --record`)")


@pytest.mark.sim
def test_the_pin_notices_a_camera_a_light_and_a_perception_default(current) -> None:
    from comani.sim.env import make_env

    _, settings = current
    with make_env("mod") as env:
        env.model.cam_fovy[0] += 1.0
        assert fingerprint(observation_settings(env)) != fingerprint(settings)
        env.model.cam_fovy[0] -= 1.0
        env.model.light_diffuse[0] *= 0.5
        assert fingerprint(observation_settings(env)) != fingerprint(settings)
    changed = json.loads(json.dumps(settings))
    changed["perception_defaults"]["refresh_share"] = 0.5
    assert fingerprint(changed) != fingerprint(settings)


if __name__ == "__main__":
    if sys.argv[1:] != ["--record"]:
        sys.exit(__doc__.rsplit("\n\n", 1)[1].strip())
    version, settings = _current()
    pins = json.loads(PINS.read_text()) if PINS.exists() else {}
    pins[str(version)] = {"fingerprint": fingerprint(settings), "settings": settings}
    PINS.write_text(json.dumps(pins, indent=1, sort_keys=True) + "\n")
    print(f"pinned perception version {version}: {pins[str(version)]['fingerprint']}")
