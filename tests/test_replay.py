"""Replays: --record keeps the right .rrd files, they read back, and `comani replay` uses them."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from comani.evaluation import fakes
from comani.evaluation.records import EPISODES_FILE, REPLAYS_DIR, read_episodes
from comani.evaluation.runner import evaluate
from comani.replay import ReplayError, ReplayRecorder, export_frames, read_frames, replay_name
from comani.tasks import PaperIndex, Suite, get_task

FAKE_POLICY = "comani.evaluation.fakes:make_policy"


def recorded_run(out: Path, record: str, trials: int = 3) -> list[dict]:
    evaluate(FAKE_POLICY, "mod", tasks="0-2", trials=trials, out_dir=out, record=record,
             image_size=24, progress=False, env_factory=fakes.make_env,
             episode_fn=fakes.run_episode)
    return read_episodes(out / EPISODES_FILE)


def component_columns(path: Path) -> set[str]:
    import rerun as rr

    schema = rr.dataframe.load_recording(str(path)).schema()
    return {f"{c.entity_path}:{c.component_name.rsplit('.', 1)[-1]}"
            for c in schema.component_columns()}


def test_record_failures_keeps_exactly_the_failed_episodes(tmp_path: Path) -> None:
    records = recorded_run(tmp_path, "failures")
    failed = [r for r in records if not r["result"]["success"]]
    assert failed and len(failed) < len(records)  # both outcomes occur
    for record in records:
        name = replay_name("mod", record["paper_index"], record["init_index"])
        assert (record["replay"] == f"{REPLAYS_DIR}/{name}") == (not record["result"]["success"])
    kept = sorted(p.name for p in (tmp_path / REPLAYS_DIR).iterdir())
    assert kept == sorted(Path(r["replay"]).name for r in failed)  # no partial files left


def test_replay_holds_frames_points_trajectory_and_progress(tmp_path: Path) -> None:
    records = recorded_run(tmp_path, "all", trials=1)
    record = records[0]
    path = tmp_path / record["replay"]
    assert path.name == "mod-00-init0.rrd"
    frames = read_frames(path)
    assert [step for step, _ in frames] == list(range(record["result"]["steps"] + 1))
    assert frames[0][1].shape == (24, 24, 3) and frames[0][1].dtype == np.uint8
    columns = component_columns(path)
    for expected in ("/world/predicted:LineStrip3D", "/plots/progress:Scalar",
                     "/world/objects:Position3D", "/world/points/patient:Position3D",
                     "/world/eef:Position3D", "/episode:Text"):
        assert expected in columns


def test_predicates_are_logged_over_time(tmp_path: Path) -> None:
    env = fakes.FakeEnv(camera=True)
    task = get_task("mod", PaperIndex(Suite.MOD, 0))
    obs = env.reset(task, 0)
    recorder = ReplayRecorder(tmp_path / "p.rrd",
                              predicates=lambda world: {"eef_right": world.eef.pos[1] < 0})
    for step in range(3):
        recorder.log_step(step, obs, env.world_state(), None)
    recorder.close()
    recorder.close()  # idempotent: the rollout and the runner may both close it
    assert "/predicates/eef_right:Scalar" in component_columns(tmp_path / "p.rrd")


def test_rerun_cli_can_read_the_file(tmp_path: Path) -> None:
    rerun = Path(sys.executable).with_name("rerun")
    if not rerun.exists() and shutil.which("rerun") is None:
        pytest.skip("no rerun CLI")
    record = recorded_run(tmp_path, "all", trials=1)[0]
    done = subprocess.run([str(rerun if rerun.exists() else "rerun"), "rrd", "print",
                           str(tmp_path / record["replay"])], capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 0, done.stderr
    assert "camera/rgb" in done.stdout


def test_export_mp4_and_png(tmp_path: Path) -> None:
    record = recorded_run(tmp_path, "all", trials=1)[0]
    path = tmp_path / record["replay"]
    n_frames = len(read_frames(path))
    video = cv2.VideoCapture(str(export_frames(path, tmp_path / "out.mp4")))
    assert int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == n_frames
    video.release()
    sheet = cv2.imread(str(export_frames(path, tmp_path / "out.png", sheet_frames=4)))
    assert sheet.shape == (24, 4 * 24, 3)
    with pytest.raises(ReplayError, match=r"\.mp4 or \.png"):
        export_frames(path, tmp_path / "out.gif")


def test_a_replay_without_camera_frames_says_so(tmp_path: Path) -> None:
    env = fakes.FakeEnv(camera=False)
    obs = env.reset(get_task("mod", PaperIndex(Suite.MOD, 0)), 0)
    recorder = ReplayRecorder(tmp_path / "blind.rrd")
    recorder.log_step(0, obs, env.world_state(), None)
    recorder.close()
    with pytest.raises(ReplayError, match="no camera frames"):
        read_frames(tmp_path / "blind.rrd")


def cli_app() -> typer.Typer:
    from cli.evaluate import register

    app = typer.Typer()
    app.callback()(lambda: None)
    register(app)
    return app


def test_cli_replay_lists_picks_and_exports(tmp_path: Path) -> None:
    records = recorded_run(tmp_path, "failures")
    failed = [k for k, r in enumerate(records) if r["replay"]]
    succeeded = [k for k, r in enumerate(records) if not r["replay"]]
    runner = CliRunner()

    listing = runner.invoke(cli_app(), ["replay", str(tmp_path)])
    assert listing.exit_code == 0
    assert Path(records[failed[0]]["replay"]).name in listing.output

    out = tmp_path / "frames.png"
    export = runner.invoke(cli_app(), ["replay", str(tmp_path), "--episode", str(failed[0]),
                                       "--export", str(out)])
    assert export.exit_code == 0, export.output
    assert cv2.imread(str(out)) is not None

    missing = runner.invoke(cli_app(), ["replay", str(tmp_path), "--episode",
                                        str(succeeded[0])])
    assert isinstance(missing.exception, ReplayError)
    assert "has no replay" in str(missing.exception)
    beyond = runner.invoke(cli_app(), ["replay", str(tmp_path), "--episode", "99"])
    assert "out of range" in str(beyond.exception)


@pytest.mark.sim
@pytest.mark.slow
def test_real_sim_failure_replay_exports(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The documented user path: a policy by import path that fails (examples/hover.py), its
    replay kept by --record failures, then `comani replay -e K --export` to mp4 and png."""
    pytest.importorskip("mujoco")
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1]))  # examples/
    evaluate("examples.hover:make_policy", "mod", tasks="0", trials=1, max_steps=30,
             record="failures", out_dir=tmp_path, progress=False)
    (record,) = read_episodes(tmp_path / EPISODES_FILE)
    assert record["result"]["success"] is False
    assert record["result"].get("error") is None, record["result"]  # it hovers, it does not crash
    assert record["replay"] == f"{REPLAYS_DIR}/mod-00-init0.rrd"
    runner = CliRunner()
    for name in ("failure.mp4", "failure.png"):
        done = runner.invoke(cli_app(), ["replay", str(tmp_path), "--episode", "0",
                                         "--export", str(tmp_path / name)])
        assert done.exit_code == 0, done.output
    video = cv2.VideoCapture(str(tmp_path / "failure.mp4"))
    assert video.get(cv2.CAP_PROP_FRAME_COUNT) == 31  # the initial frame and 30 steps
    assert cv2.imread(str(tmp_path / "failure.png")) is not None
