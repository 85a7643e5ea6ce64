"""The wheel, installed in a fresh venv and run outside the checkout: it carries the default
model, its card and the demo data, found through the package's resources.

Offline and fast: the wheel is built without build isolation from a copy of the source tree,
and the fresh venv reaches this venv's dependencies through a .pth file (they come after its
own site-packages, so the wheel's uwbposed is the one imported)."""

from __future__ import annotations

import json
import shutil
import site
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
# What is not part of the source: caches, builds, this checkout's venv.
NOT_SOURCE = (".git", ".venv", "build", "dist", "*.egg-info", "__pycache__", ".mypy_cache", ".pytest_cache",
              ".ruff_cache", "reports", "out")


def _run(*cmd: str | Path, cwd: Path) -> subprocess.CompletedProcess[str]:
    r = subprocess.run([str(c) for c in cmd], cwd=cwd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, f"{cmd}: {r.returncode}\n{r.stdout}\n{r.stderr}"
    return r


def wheel_venv(tmp: Path, venv: Path | None = None) -> Path:
    """A copy of this source tree in ``tmp/src`` and a fresh venv (default ``tmp/venv``) with its
    wheel installed; the venv's bin/ folder."""
    src = tmp / "src"
    shutil.copytree(REPO, src, ignore=shutil.ignore_patterns(*NOT_SOURCE))
    _run(sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", tmp / "dist", src,
         cwd=tmp)
    (wheel,) = (tmp / "dist").glob("uwbposed-*.whl")
    venv = venv or tmp / "venv"
    _run(sys.executable, "-m", "venv", "--without-pip", venv, cwd=tmp)
    python = venv / "bin" / "python"
    _run(sys.executable, "-m", "pip", "--python", python, "install", "-q", "--no-deps", wheel, cwd=tmp)
    purelib = _run(python, "-c", "import sysconfig; print(sysconfig.get_path('purelib'))", cwd=tmp).stdout.strip()
    (Path(purelib) / "dependencies.pth").write_text("\n".join(site.getsitepackages()) + "\n")
    return venv / "bin"


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The bin/ folder of a fresh venv with the wheel of this source tree installed."""
    return wheel_venv(tmp_path_factory.mktemp("wheel"))


@pytest.mark.slow
def test_the_wheel_replays_with_its_default_model_outside_the_checkout(installed: Path, tmp_path: Path) -> None:
    info = json.loads(_run(installed / "uwbposed", "model", "info", "--json", cwd=tmp_path).stdout)
    model = Path(info["path"])
    assert installed.parent in model.parents and model.name == "default.onnx"  # the wheel's copy
    assert model.with_suffix(".json").is_file() and info["card"] == str(model.with_suffix(".md"))
    assert info["sha256"] == json.loads(
        _run(sys.executable, "-m", "uwbposed", "model", "info", "--json", cwd=REPO).stdout)["sha256"]
    demo = model.parent.parent / "data" / "demo.uwblog"  # the demo data, in the wheel too
    r = _run(installed / "uwbposed", "replay", demo, cwd=tmp_path)
    summary = json.loads(r.stderr.strip().splitlines()[-1])["summary"]
    assert summary["frames"] > 0 and summary["postures_entered"]
    r = _run(installed / "uwbposed", "demo", cwd=tmp_path)
    assert "stand-in Tello received" in r.stdout
    version = _run(installed / "uwbposed", "--version", cwd=tmp_path).stdout.split()
    assert version == ["uwbposed", _run(sys.executable, "-m", "uwbposed", "--version", cwd=REPO).stdout.split()[1]]
