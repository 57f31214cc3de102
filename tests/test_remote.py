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
    assert client.metadata["name"] == "fake"
    assert client.observation_keys == fakes.FakePolicy.observation_keys  # declared over the wire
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
        # planning asks the server for its declarations (one connection); a worker holds one
        # connection, and under load one worker may finish every episode before the other
        # connects, so the evaluation opened two or three
        assert 2 <= len(built) <= 3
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
        assert obs["observation/wrist_image"].dtype == np.uint8
        return {"actions": np.tile(np.concatenate([state[:6], [1.0]]), (4, 1))}


def test_openpi_variant_sends_libero_keys_and_no_reset() -> None:
    obs = {"eef_pos": np.array([0.1, 0.2, 0.3]), "eef_quat": np.array([1.0, 0, 0, 0]),
           "gripper_opening": np.array([0.04]), "front_rgb": np.zeros((8, 8, 3), np.uint8),
           "wrist_rgb": np.ones((8, 8, 3), np.uint8)}
    mapped = to_openpi_obs(obs, "Put the bowl on the plate.")
    assert np.allclose(mapped["observation/state"], [0.1, 0.2, 0.3, 0, 0, 0, 0.04])
    assert mapped["prompt"] == "Put the bowl on the plate."
    assert mapped["observation/image"].max() == 0 and mapped["observation/wrist_image"].min() == 1
    with PolicyServer(OpenpiLikePolicy(), port=0) as running:
        client = RemotePolicy(f"ws://127.0.0.1:{running.port}", variant="openpi")
        client.reset(TASK.instruction, TASK.subtasks[0])
        out = client.infer(obs)
        assert out["actions"].shape == (4, 7)
        assert np.allclose(out["actions"][0, :3], [0.1, 0.2, 0.3])
        assert client.observation_keys == {"front_rgb", "wrist_rgb"}  # always needed


# ------------------------------------------------------------------ issue 16: wire robustness


class SlowFirstCallPolicy(fakes.FakePolicy):
    """Takes ``delay`` s over the server's first ``infer``; answers every later call at once."""

    calls = 0  # over every connection's policy

    def __init__(self, delay: float) -> None:
        super().__init__()
        self.delay = delay

    def infer(self, obs: Mapping[str, Any]) -> dict[str, Any]:
        SlowFirstCallPolicy.calls += 1
        if SlowFirstCallPolicy.calls == 1:
            import time

            time.sleep(self.delay)
        return super().infer(obs)


def test_replies_after_a_timeout_answer_their_own_request() -> None:
    from policies.remote import RemoteConnectionError

    obs = fakes.FakeEnv().reset(TASK, 0)
    with PolicyServer(lambda: SlowFirstCallPolicy(1.5), port=0) as running:
        client = RemotePolicy(f"ws://127.0.0.1:{running.port}", timeout_s=0.5)
        client.reset(TASK.instruction, TASK.subtasks[0])
        with pytest.raises(RemoteConnectionError, match=r"sent nothing for 0\.5 s"):
            client.infer(obs)
        # the late chunk must not answer the reset, nor the reset's ok the next infer
        client.reset(TASK.instruction, TASK.subtasks[0])
        for _ in range(3):
            out = client.infer(obs)
            assert out["actions"].shape == (1, 7) and "ok" not in out
        client.close()


def test_ids_skip_a_stale_answer_on_the_same_connection() -> None:
    with PolicyServer(fakes.FakePolicy(), port=0) as running:
        client = RemotePolicy(f"ws://127.0.0.1:{running.port}")
        client._ws.send(packb({"__comani__": "reset", "instruction": TASK.instruction,
                               "graph": TASK.subtasks[0].to_dict(), "__id__": -5}))
        obs = fakes.FakeEnv().reset(TASK, 0)
        client.reset(TASK.instruction, TASK.subtasks[0])  # the -5 answer arrives first
        assert client.infer(obs)["actions"].shape == (1, 7)


@pytest.mark.parametrize("frame", [
    b"\xc1\xc1 not msgpack",
    b"",
    "a text frame",
    packb({"__ndarray__": True, "data": b"\x00" * 5, "dtype": "<f4", "shape": [2, 3]}),
    packb([1, 2, 3]),
])
def test_a_malformed_frame_is_answered_and_the_connection_kept(frame: Any) -> None:
    from websockets.sync.client import connect

    obs = fakes.FakeEnv().reset(TASK, 0)
    with PolicyServer(fakes.FakePolicy(), port=0) as running, \
            connect(f"ws://127.0.0.1:{running.port}", proxy=None) as ws:
        unpackb(ws.recv(timeout=5))  # metadata
        ws.send(frame)
        assert "malformed request" in unpackb(ws.recv(timeout=5))["__error__"]
        ws.send(packb({"__comani__": "reset", "instruction": TASK.instruction,
                       "graph": TASK.subtasks[0].to_dict(), "__id__": 1}))
        assert unpackb(ws.recv(timeout=5)) == {"ok": True, "__id__": 1}
        ws.send(packb({**obs, "prompt": TASK.instruction, "__id__": 2}))
        assert unpackb(ws.recv(timeout=5))["actions"].shape == (1, 7)


def test_a_killed_server_gives_error_records_and_a_restart_resumes(tmp_path: Path) -> None:
    common: dict[str, Any] = dict(tasks="0-2", trials=2, progress=False,
                                  env_factory=fakes.make_env)
    evaluate("comani.evaluation.fakes:make_policy", "mod", out_dir=tmp_path / "local",
             episode_fn=fakes.run_episode, **common)
    server = PolicyServer(fakes.FakePolicy, port=0).start()
    url = f"ws://127.0.0.1:{server.port}"
    played: list[int] = []

    def rollout_then_kill(env: Any, policy: Any, *args: Any, **kwargs: Any) -> Any:
        result = fakes.run_episode(env, policy, *args, **kwargs)
        played.append(1)
        if len(played) == 2:  # the server dies after the second episode
            server.close()
            policy._policy._ws.close()
        return result

    summary = evaluate("remote", "mod", out_dir=tmp_path / "remote", episode_fn=rollout_then_kill,
                       policy_kwargs={"url": url, "timeout_s": 5}, **common)
    assert summary.finished == 2 and summary.unevaluated == 4
    assert set(summary.not_evaluated) == {"RemoteConnectionError"}
    with PolicyServer(fakes.FakePolicy, port=int(url.rsplit(":", 1)[1])):
        again = evaluate("remote", "mod", out_dir=tmp_path / "remote",
                         episode_fn=fakes.run_episode, policy_kwargs={"url": url, "timeout_s": 5},
                         **common)
    assert again.ran == 4 and again.unevaluated == 0 and again.finished == 6

    def results(run: str) -> list[Any]:
        from comani.evaluation.records import effective_records

        chosen = effective_records(read_episodes(tmp_path / run / EPISODES_FILE))
        return [({k: v for k, v in r["result"].items() if k != "wall_time"})
                for _, r in sorted(chosen.items())]

    assert results("remote") == results("local")


def test_serve_on_a_port_in_use_or_with_an_unbuildable_policy_is_one_line(
        capsys: pytest.CaptureFixture[str]) -> None:
    from cli.main import main

    with PolicyServer(fakes.FakePolicy(), port=0) as running:
        code = main(["serve", "-p", "comani.evaluation.fakes:make_policy", "--port",
                     str(running.port)])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "another --port" in err
    code = main(["serve", "-p", "comani.evaluation.fakes:FakeEnv", "--policy-arg", "x=1"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "could not build policy" in err


class _TrackingPolicy(fakes.FakePolicy):
    """A fake that, like Point Policy, needs tracked entity points."""

    point_mode = "track"


def test_a_served_tracking_policy_is_evaluated_with_tracked_points(tmp_path: Path) -> None:
    import json

    with PolicyServer(_TrackingPolicy, port=0) as running:
        url = f"ws://127.0.0.1:{running.port}"
        assert RemotePolicy(url).point_mode == "track"
        evaluate("remote", "mod", out_dir=tmp_path / "run", tasks="0", trials=1, progress=False,
                 env_factory=fakes.make_env, episode_fn=fakes.run_episode,
                 policy_kwargs={"url": url})
    # planned with the server's mode (else the worker's check refuses the mismatch)
    assert json.loads((tmp_path / "run" / "run.json").read_text())["point_mode"] == "track"
    with PolicyServer(fakes.FakePolicy(), port=0) as plain:
        assert RemotePolicy(f"ws://127.0.0.1:{plain.port}").point_mode == "sample"
