"""The websocket policy adapter on loopback (127.0.0.1 only): wire format, round trips, errors."""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from comani.evaluation import fakes
from comani.evaluation.records import EPISODES_FILE, read_episodes
from comani.evaluation.runner import evaluate
from comani.tasks import PaperIndex, Suite, all_tasks, get_task
from policies.remote import (
    PolicyServer,
    RemotePolicy,
    RemotePolicyError,
    packb,
    subtask_from_dict,
    to_openpi_obs,
    unpackb,
)

pytest.importorskip("websockets")

TASK = get_task("mod", PaperIndex(Suite.MOD, 5))


@pytest.fixture
def server() -> Iterator[PolicyServer]:
    with PolicyServer(fakes.FakePolicy(), host="127.0.0.1", port=0, name="fake") as running:
        yield running


def test_arrays_keep_dtype_shape_and_values() -> None:
    message = {
        "f32": np.arange(6, dtype=np.float32).reshape(2, 3),
        "img": np.random.default_rng(0).integers(0, 255, (4, 5, 3), dtype=np.uint8),
        "i64": np.array([-1, 2**40]),
        "mask": np.array([True, False]),
        "names": np.array(["bowl", "wine_bottle"]),
        "objects": np.array(["plate", "stove"], dtype=object),
        "scalar": np.float32(0.25),
        "nested": {"list": [1, "a", None], "empty": np.zeros((0, 7))},
    }
    back = unpackb(packb(message))
    for key in ("f32", "img", "i64", "mask", "names"):
        assert back[key].dtype == message[key].dtype and back[key].shape == message[key].shape
        assert np.array_equal(back[key], message[key])
    assert back["objects"].tolist() == ["plate", "stove"]
    assert back["scalar"] == 0.25 and isinstance(back["scalar"], np.float32)
    assert back["nested"]["list"] == [1, "a", None] and back["nested"]["empty"].shape == (0, 7)
    back["f32"][0, 0] = 9.0  # decoded arrays are writable copies, not views of the message


def test_subtask_graphs_survive_the_wire() -> None:
    for task in all_tasks():
        for subtask in task.subtasks:
            assert subtask_from_dict(unpackb(packb(subtask.to_dict())),
                                     subtask.instruction) == subtask


def test_round_trip_matches_the_local_policy(server: PolicyServer) -> None:
    client = RemotePolicy(f"ws://127.0.0.1:{server.port}")
    assert client.metadata["name"] == "fake" and client.observation_keys == frozenset()
    local, env = fakes.FakePolicy(), fakes.FakeEnv()
    obs = env.reset(TASK, 3)
    for policy in (client, local):
        policy.reset(TASK.instruction, TASK.subtasks[0])
    remote_out, local_out = client.infer(obs), local.infer(obs)
    assert np.array_equal(remote_out["actions"], local_out["actions"])
    assert remote_out["progress"] == local_out["progress"]
    client.close()


def test_server_errors_fail_the_call_and_the_server_goes_on() -> None:
    with PolicyServer(fakes.FakePolicy("raise"), port=0) as running:
        client = RemotePolicy(f"ws://127.0.0.1:{running.port}")
        client.reset(TASK.instruction, TASK.subtasks[0])
        obs = fakes.FakeEnv().reset(TASK, 0)
        for _ in range(2):
            with pytest.raises(RemotePolicyError, match="RuntimeError: fake policy failure"):
                client.infer(obs)


def test_unreachable_server_says_how_to_start_one() -> None:
    with pytest.raises(RemotePolicyError, match="comani serve"):
        RemotePolicy("ws://127.0.0.1:9", timeout_s=2)
    with pytest.raises(ValueError, match="ws://"):
        RemotePolicy("http://127.0.0.1:8000")


def test_two_workers_share_a_server_with_a_policy_per_connection(tmp_path: Path) -> None:
    common: dict[str, Any] = dict(tasks="0-2", trials=3, progress=False,
                                  env_factory=fakes.make_env, episode_fn=fakes.run_episode)
    built: list[fakes.FakePolicy] = []

    def factory() -> fakes.FakePolicy:
        built.append(fakes.FakePolicy())
        return built[-1]

    with PolicyServer(factory, port=0) as running:
        evaluate("remote", "mod", out_dir=tmp_path / "remote", workers=2,
                 policy_kwargs={"url": f"ws://127.0.0.1:{running.port}"}, **common)
        # a worker holds one connection; under load one worker may finish every episode
        # before the other connects, so the evaluation opened one or two
        assert 1 <= len(built) <= 2
        before = len(built)
        clients = [RemotePolicy(f"ws://127.0.0.1:{running.port}") for _ in range(2)]
        for client in clients:
            client.reset(TASK.instruction, TASK.subtasks[0])
        assert len(built) == before + 2  # one policy per connection, never shared
    evaluate("comani.evaluation.fakes:make_policy", "mod", out_dir=tmp_path / "local", **common)

    def results(run: str) -> list[Any]:
        records = read_episodes(tmp_path / run / EPISODES_FILE)
        return [({k: v for k, v in r["result"].items() if k != "wall_time"})
                for r in sorted(records, key=lambda r: (r["code_id"], r["init_index"]))]

    assert results("remote") == results("local")
    assert read_episodes(tmp_path / "remote" / EPISODES_FILE)[0]["policy"] == "remote"


class OpenpiLikePolicy:
    """Answers only if it gets openpi's LIBERO keys (what a stock openpi server would need)."""

    observation_keys: frozenset[str] = frozenset()

    def reset(self, instruction: str, graph: Any) -> None:
        raise AssertionError("an openpi server gets no reset message")

    def infer(self, obs: Mapping[str, Any]) -> dict[str, Any]:
        state = obs["observation/state"]
        assert obs["observation/image"].dtype == np.uint8 and state.shape == (7,)
        return {"actions": np.tile(np.concatenate([state[:6], [1.0]]), (4, 1))}


def test_openpi_variant_sends_libero_keys_and_no_reset() -> None:
    obs = {"eef_pos": np.array([0.1, 0.2, 0.3]), "eef_quat": np.array([1.0, 0, 0, 0]),
           "gripper_opening": np.array([0.04]), "rgb": np.zeros((8, 8, 3), np.uint8)}
    mapped = to_openpi_obs(obs, "Put the bowl on the plate.")
    assert np.allclose(mapped["observation/state"], [0.1, 0.2, 0.3, 0, 0, 0, 0.04])
    assert mapped["prompt"] == "Put the bowl on the plate."
    with PolicyServer(OpenpiLikePolicy(), port=0) as running:
        client = RemotePolicy(f"ws://127.0.0.1:{running.port}", variant="openpi")
        client.reset(TASK.instruction, TASK.subtasks[0])
        out = client.infer(obs)
        assert out["actions"].shape == (4, 7)
        assert np.allclose(out["actions"][0, :3], [0.1, 0.2, 0.3])
        assert client.observation_keys == {"rgb"}  # the image is always needed
