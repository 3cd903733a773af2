"""A wheel built from the repository is a working n2n: it carries every card and default file,
and its CLI runs from outside the source tree."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
SOURCES = ("pyproject.toml", "README.md", "n2n", "registry")  # what a wheel build reads


def _shipped_files() -> dict[str, Path]:
    """Wheel path -> source file, for every file the installed package needs."""
    files = {p.relative_to(REPO).as_posix(): p for p in (REPO / "n2n").rglob("*")
             if p.is_file() and "__pycache__" not in p.parts and p.suffix != ".pyc"}
    files.update({"n2n/cards/" + p.relative_to(REPO / "registry").as_posix(): p
                  for p in (REPO / "registry").rglob("*") if p.is_file() and "__pycache__" not in p.parts})
    return files


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    src = tmp_path_factory.mktemp("src")
    for name in SOURCES:  # a copy, so the build leaves no build/ or egg-info in the checkout
        copy = shutil.copytree if (REPO / name).is_dir() else shutil.copy2
        copy(REPO / name, src / name, **({"ignore": shutil.ignore_patterns("__pycache__")} if copy is shutil.copytree else {}))
    dist = tmp_path_factory.mktemp("dist")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(dist),
                    str(src)], check=True, capture_output=True, text=True)
    (built,) = dist.glob("n2n-*.whl")
    return built


def test_wheel_holds_every_module_card_and_default(wheel):
    with zipfile.ZipFile(wheel) as zf:
        names = set(zf.namelist())
        missing = sorted(set(_shipped_files()) - names)
        assert not missing, f"missing from the wheel: {missing}"
        assert "n2n/config/defaults.yaml" in names
        assert zf.read("n2n/cards/dataset/synthetic.yaml") == (REPO / "registry/dataset/synthetic.yaml").read_bytes()


@pytest.mark.slow  # about a minute on 2 shared CPU cores: a cold install imports torch three times
def test_installed_wheel_runs_outside_the_source_tree(wheel, tmp_path):
    site = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(site), str(wheel)],
                   check=True, capture_output=True, text=True)
    experiments = shutil.copytree(REPO / "experiments", tmp_path / "user" / "experiments")
    cwd = tmp_path / "elsewhere"
    cwd.mkdir()
    env = {**os.environ, "PYTHONPATH": str(site), "N2N_CACHE": str(tmp_path / "cache"), "OMP_NUM_THREADS": "1"}

    def n2n(*args: str) -> str:
        proc = subprocess.run([sys.executable, "-c", "from n2n.cli import main; main()", *args], cwd=cwd, env=env,
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, proc.stderr
        return proc.stdout

    where = subprocess.run([sys.executable, "-c", "import n2n; print(n2n.__file__)"], cwd=cwd, env=env,
                           capture_output=True, text=True, check=True).stdout.strip()
    assert Path(where).is_relative_to(site), where  # the installed copy, not the checkout

    listed = n2n("registry", "list")
    for line in ("fusion:", "  early ", "  interleaved ", "dataset:",
                 "The procedural social-navigation dataset"):  # a card's description, read from the wheel
        assert line in listed, listed

    shown = n2n("config", "show", str(experiments / "quickstart.yaml"))
    assert shown.startswith("# ") and " hash " in shown.splitlines()[0]
    assert "fusion:" in shown and "episodes_per_scenario:" in shown  # defaults.yaml and the signature defaults
