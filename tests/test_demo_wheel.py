"""`foresight demo` from a built wheel installed in a fresh venv, run outside the source checkout.

The wheel must carry the shipped configs (package data: foresight_pl/configs links to the top-level configs/
in the checkout), byte for byte the checkout's. The fresh venv reaches the already-installed dependencies
(torch, lightning, ...) through a .pth file, so the test installs only the wheel itself.
"""

from __future__ import annotations

import os
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _run(cmd: list[str], **kwargs) -> subprocess.CompletedProcess:
    done = subprocess.run(cmd, capture_output=True, text=True, **kwargs)
    assert done.returncode == 0, f"{cmd[:4]} failed:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
    return done


@pytest.mark.slow
def test_demo_runs_from_a_wheel_installed_in_a_fresh_venv_outside_the_checkout(tmp_path):
    wheels = tmp_path / "wheels"
    # --no-build-isolation: this venv's setuptools builds it (no download)
    _run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", str(wheels), REPO])
    (wheel,) = wheels.glob("foresight_pl-*.whl")
    shipped = sorted(p for p in (REPO / "configs").rglob("*.yaml"))
    assert len(shipped) > 20
    with zipfile.ZipFile(wheel) as z:
        for p in shipped:  # every config, as a file with the checkout's bytes
            assert z.read(f"foresight_pl/configs/{p.relative_to(REPO / 'configs').as_posix()}") == p.read_bytes()

    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", str(venv)])
    python = venv / "bin" / "python"
    site = Path(_run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"]).stdout.strip())
    # the dependencies from this venv; its own .pth files (the editable foresight_pl) are not read from there
    (site / "dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    _run([sys.executable, "-m", "pip", "--python", str(python), "install", "-q", "--no-deps", str(wheel)])

    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    where = _run([str(python), "-c", "import foresight_pl; print(foresight_pl.__file__)"], cwd=elsewhere, env=env)
    package = Path(where.stdout.strip()).parent
    assert package.is_relative_to(venv) and not package.is_relative_to(REPO)  # the wheel's copy, not the checkout
    demo = _run(
        [str(venv / "bin" / "foresight"), "demo", "--data", "synthetic", "--episodes", "30", "--pretrain-episodes",
         "6", "--predictor-epochs", "1", "--detector-epochs", "1", "--out", "demo"],
        cwd=elsewhere, env=env, timeout=600,
    )  # fmt: skip
    # every stage read the installed configs
    assert f"--config {package / 'configs' / 'eval' / 'cpu_small.yaml'}" in demo.stdout
    assert str(REPO / "configs") not in demo.stdout
    report = elsewhere / "demo" / "eval" / "results.md"
    assert report.is_file() and "binned_linear/pixels+edges" in report.read_text()
    assert f"report: {Path('demo') / 'eval' / 'results.md'}" in demo.stdout
