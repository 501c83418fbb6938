"""The package as a user installs it: a wheel (not an editable checkout) whose shipped policy flies from anywhere."""

import os
import subprocess
import sys
import venv
import zipfile
from pathlib import Path

import pytest

from swarmnav.policies import FLOWN_POLICY_FILE, FLOWN_POLICY_FOLDER

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(out), str(ROOT)],
                   check=True, capture_output=True)  # fmt: skip
    (path,) = out.glob("swarmnav-*.whl")
    return path


def test_the_wheel_carries_the_flown_policy_and_no_training_runs(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    assert f"swarmnav/policies/{FLOWN_POLICY_FOLDER}/{FLOWN_POLICY_FILE}" in names
    assert not any(n.endswith("checkpoint.pt") for n in names)  # training checkpoints stay in the repository


@pytest.mark.slow
def test_sil_flies_the_installed_policy_from_another_directory(wheel, tmp_path):
    """A fresh venv (the machine's packages visible, this checkout not) with the wheel installed: `swarmnav sil`
    from an empty directory finds its policy inside the installed package."""
    env_dir = tmp_path / "venv"
    venv.create(env_dir, system_site_packages=True, with_pip=False)
    python = env_dir / "bin" / "python"
    subprocess.run([sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps", "-q", str(wheel)], check=True,
                   capture_output=True)  # fmt: skip
    where = tmp_path / "elsewhere"
    where.mkdir()
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    located = subprocess.run([str(python), "-c", "import swarmnav.sim_hil.sil as s; print(s.DEFAULT_POLICY)"], cwd=where,
                             env=env, capture_output=True, text=True, check=True)  # fmt: skip
    assert str(env_dir) in located.stdout and located.stdout.strip().endswith(FLOWN_POLICY_FILE)
    run = subprocess.run([str(env_dir / "bin" / "swarmnav"), "sil", "--episodes", "1", "--json", "sil.json"], cwd=where,
                         env=env, capture_output=True, text=True, timeout=300)  # fmt: skip
    assert run.returncode == 0, run.stderr[-2000:]
    assert (where / "sil.json").exists()
