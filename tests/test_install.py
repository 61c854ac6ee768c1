"""A non-editable install builds the same datasets as the checkout (recipes and weights ship)."""

import json
import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _copy_source(dst: Path) -> Path:
    """The project's source files in ``dst`` (pip and setuptools write build/ and *.egg-info next
    to the sources, so the checkout itself is never built in)."""
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info")
    shutil.copytree(REPO / "packbench", dst / "packbench", ignore=ignore)
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO / name, dst / name)
    return dst


def _fresh_venv(root: Path) -> Path:
    """A new venv whose only packbench is the one pip installs; its dependencies (and pip and
    setuptools, so no index is needed) come from this interpreter's site-packages via a .pth."""
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(root)], check=True)
    python = root / "bin" / "python"
    purelib = subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                             check=True, capture_output=True, text=True).stdout.strip()
    ours = dict.fromkeys([sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]])
    # plain path lines: the .pth files inside those folders (the editable install's finder) do not run
    (Path(purelib) / "_parent_env.pth").write_text("".join(p + "\n" for p in ours))
    return python


def _prepare(python: Path, home: Path, cwd: Path, extra_env: dict, *args: str) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"} | {"PACKBENCH_HOME": str(home)} | extra_env
    out = subprocess.run([str(python), "-m", "packbench.cli", "prepare", *args, "--workers", "0", "--json",
                          "--no-progress"], cwd=cwd, env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-2000:]
    manifest = json.loads((Path(json.loads(out.stdout)["path"]) / "manifest.json").read_text())
    return {k: manifest[k] for k in ("config_hash", "content_hash", "env_hints")}


@pytest.mark.slow
def test_install__a_wheel_install_prepares_the_same_datasets_as_the_checkout(tmp_path):
    src = _copy_source(tmp_path / "src")
    python = _fresh_venv(tmp_path / "venv")
    pip = subprocess.run([str(python), "-m", "pip", "install", "--no-deps", "--no-build-isolation", "--no-index",
                          "--ignore-installed", "--disable-pip-version-check", "-q", str(src)],
                         capture_output=True, text=True)
    assert pip.returncode == 0, pip.stderr[-2000:]
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    where = subprocess.run([str(python), "-c", "import packbench; print(packbench.__file__)"], cwd=elsewhere,
                           capture_output=True, text=True, env={k: v for k, v in os.environ.items()
                                                                if k != "PYTHONPATH"})
    installed = Path(where.stdout.strip()).parent
    assert installed.is_relative_to(tmp_path / "venv"), where  # the wheel's copy, not the checkout
    # every data file of the package ships: recipes, learned and heuristic weights
    data = {p.relative_to(REPO / "packbench") for p in (REPO / "packbench").rglob("*")
            if p.is_file() and p.suffix not in (".py", ".pyc")}
    assert {Path("recipes/general.yaml"), Path("learned/weights/general.pt"),
            Path("baselines/weights/surface-blockout.json")} <= data
    assert [str(p) for p in sorted(data) if not (installed / p).is_file()] == []

    for args in (["blockout"], ["general", "--limit", "5"]):
        wheel = _prepare(python, tmp_path / "home-wheel", elsewhere, {}, *args)
        checkout = _prepare(Path(sys.executable), tmp_path / "home-checkout", elsewhere, {"PYTHONPATH": str(REPO)},
                            *args)
        assert wheel == checkout, args
    assert wheel["env_hints"]["dg"] == 1  # General's recipe file was read, not an empty recipe
