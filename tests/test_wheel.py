"""CoMani works as an installed wheel, without its source tree: ``comani tasks`` and
``comani table --reference paper`` run from a directory outside the checkout, importing the
installed package (scene files, the paper's reference CSVs and the ``cli`` and ``policies``
packages come from the wheel).

The fresh virtual environment gets the dependencies without a network: a ``.pth`` line puts the
checkout's ``.venv`` site-packages on its path (plain path lines, so the editable install there
is not activated), and the wheel is installed ``--no-deps`` into the fresh environment itself.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
#: What the build needs from the checkout; copied, so the build leaves no build/ or egg-info
#: behind in the working tree.
BUILD_INPUTS = ("pyproject.toml", "README.md", "comani", "cli", "policies")
#: Files the wheel must carry besides modules (each is read at run time).
PACKAGE_DATA = ("comani/data/scenes/mod.json", "comani/data/scenes/act.json",
                "comani/data/scenes/seq.json", "comani/data/reference/table2_mod_sr.csv",
                "comani/data/reference/table3_act_acsr.csv",
                "comani/data/reference/table4_seq.csv",
                "comani/data/reference/table5_mod_ablation.csv",
                "policies/graphpoint/checkpoints/graphpoint-small-mod.pt",
                "policies/graphpoint/checkpoints/graphpoint-small-act.pt",
                "policies/graphpoint/checkpoints/graphpoint-small-mod-act.pt")


def _run(args: list[str | Path], cwd: Path, env: dict[str, str] | None = None,
         timeout: float = 300) -> subprocess.CompletedProcess[str]:
    done = subprocess.run([str(a) for a in args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=timeout)
    assert done.returncode == 0, f"{args} failed:\n{done.stdout}\n{done.stderr}"
    return done


def _build_wheel(tmp_path: Path) -> Path:
    source = tmp_path / "source"
    source.mkdir()
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info")
    for name in BUILD_INPUTS:
        path = REPO / name
        if path.is_dir():
            shutil.copytree(path, source / name, ignore=ignore)
        elif path.exists():
            shutil.copy2(path, source / name)
    dist = tmp_path / "dist"
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
          "--no-index", "-q", "-w", dist, source], cwd=tmp_path)
    (wheel,) = dist.glob("comani-*.whl")
    return wheel


def _fresh_env(tmp_path: Path, wheel: Path) -> Path:
    """A new venv that sees this interpreter's site-packages as plain paths, with the wheel
    installed into its own site-packages."""
    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", venv], cwd=tmp_path)
    python = venv / "bin" / "python"
    own = Path(_run([python, "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
                    cwd=tmp_path).stdout.strip())
    shared = Path(sysconfig.get_path("purelib"))
    extra = [shared] + [Path(line) for pth in shared.glob("*.pth")  # e.g. rerun_sdk.pth
                        for line in pth.read_text().splitlines()
                        if line and not line.startswith(("import", "#")) and Path(line).is_dir()]
    (own / "comani_test_dependencies.pth").write_text("".join(f"{p}\n" for p in extra))
    # --ignore-installed: never touch the editable comani that the shared path also shows
    _run([python, "-m", "pip", "install", "--no-deps", "--no-index", "--ignore-installed", "-q",
          wheel], cwd=tmp_path)
    return venv


@pytest.mark.slow
def test_the_wheel_runs_tasks_and_the_paper_table_outside_the_checkout(tmp_path: Path) -> None:
    wheel = _build_wheel(tmp_path)
    names = set(zipfile.ZipFile(wheel).namelist())
    missing = [name for name in PACKAGE_DATA if name not in names]
    assert not missing, f"the wheel lacks {missing}"
    assert any(name.startswith("cli/") for name in names)
    assert any(name.startswith("policies/registry") for name in names)

    venv = _fresh_env(tmp_path, wheel)
    elsewhere = tmp_path / "elsewhere"
    shutil.copytree(REPO / "results" / "runs" / "scripted-mod", elsewhere / "scripted-mod")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    env.update(MUJOCO_GL=env.get("MUJOCO_GL", "egl"), COLUMNS="200")  # no wrapped rows
    where = _run([venv / "bin" / "python", "-c",
                  "import cli, comani, policies; "
                  "print(comani.__file__, cli.__file__, policies.__file__, sep='\\n')"],
                 cwd=elsewhere, env=env).stdout.split()
    own = Path(_run([venv / "bin" / "python", "-c",
                     "import sysconfig; print(sysconfig.get_path('purelib'))"],
                    cwd=elsewhere, env=env).stdout.strip())
    for module_file in where:
        assert Path(module_file).resolve().is_relative_to(own.resolve()), (
            f"{module_file} is not the installed copy under {own}")

    tasks = _run([venv / "bin" / "comani", "tasks"], cwd=elsewhere, env=env).stdout
    assert "Put the bowl on the stove" in tasks, tasks[:500]
    table = _run([venv / "bin" / "comani", "table", "scripted-mod", "--reference", "paper"],
                 cwd=elsewhere, env=env).stdout
    assert "scripted" in table and "GraphPoint" in table, table[:2000]
