"""Reliability round 2 (issue 33): nothing destroyed that foresight did not make, no guessed label or alarm.

Data loss: every replacing command writes beside its target and swaps in when complete, so the user's
directory (or the previous output) is byte-for-byte the same after a refusal, a failure, SIGINT or SIGKILL.
The kill tests run the installed console script and signal it once its temp directory holds output.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from foresight_pl.cli import main as cli_main
from foresight_pl.io.staging import TMP_TAG

ROOT = Path(__file__).resolve().parents[1]
EXE = str(Path(sys.executable).with_name("foresight"))


def digest(path: Path) -> dict[str, str]:
    """{relative path: sha256} of every file under `path` (directories included by name)."""
    out = {}
    for p in sorted(path.rglob("*")):
        out[str(p.relative_to(path))] = hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir"
    return out


def one_error_line(capsys) -> str:
    """The single `foresight: error:` line on stderr (asserting there is one and no traceback)."""
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.startswith("foresight: error:")]
    assert len(lines) == 1 and "Traceback" not in err, err[-3000:]
    return lines[0]


def refused(argv: list[str], capsys) -> str:
    """Run the CLI in-process; it must exit 2 with one error line -> that line."""
    assert cli_main(argv) == 2
    return one_error_line(capsys)


def stages(target: Path) -> list[Path]:
    """Temp directories beside `target` (of any process)."""
    return sorted(target.parent.glob(f".{target.name}{TMP_TAG}*"))


def interrupted(argv_for, olds: dict[tuple[str, str], Path], started: str) -> None:
    """Run the console script `argv_for(key, old)` for every (command, signal) key at once, each on its own copy
    of the old output, and send the signal once its temp directory holds `started`: each copy is byte-identical
    afterwards; a SIGINTed run removed its temp directory, a SIGKILLed one left it beside."""
    before = {k: digest(p) for k, p in olds.items()}
    procs = {
        k: subprocess.Popen([EXE, *argv_for(k, p)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        for k, p in olds.items()
    }
    waiting, deadline = set(procs), time.monotonic() + 240
    while waiting:
        for k in sorted(waiting):
            proc = procs[k]
            assert proc.poll() is None, f"{k} finished before it could be interrupted: {proc.stderr.read()[-2000:]}"
            if (olds[k].parent / f".{olds[k].name}{TMP_TAG}{proc.pid}" / started).exists():
                proc.send_signal(getattr(signal, k[1]))
                waiting.discard(k)
        assert time.monotonic() < deadline, f"no temp output appeared for {sorted(waiting)}"
        time.sleep(0.02)
    for k, proc in procs.items():
        rc = proc.wait(timeout=120)
        assert rc != 0, (k, proc.stderr.read()[-2000:])
        assert digest(olds[k]) == before[k], f"{k}: the old output changed"
        if k[1] == "SIGINT":
            assert not stages(olds[k]), f"{k}: an interrupted run left its temp directory"
        else:
            assert rc == -signal.SIGKILL and stages(olds[k]), k


# ------------------------------------------------------------------------------------------- data sets
@pytest.fixture(scope="module")
def sources(tmp_path_factory) -> dict[str, Path]:
    """What the replacing commands read: two 30-episode rollout sets at 16 px and a 40-demo HDF5 file."""
    from foresight_pl.data.synthetic import write_synthetic
    from foresight_pl.testing.robot_formats import write_hdf5

    root = tmp_path_factory.mktemp("sources")
    for name, seed in (("a", 1), ("b", 2)):
        write_synthetic(root / name, num_episodes=30, seed=seed, size=16, max_calls_per_shard=200)
    write_hdf5(root / "src.hdf5", lengths=(60,) * 40, size=(32, 32))
    return {"a": root / "a", "b": root / "b", "hdf5": root / "src.hdf5"}


def test_overwrite_keeps_the_old_data_set_through_sigint_and_sigkill(sources, tiny_rollouts, tmp_path, capsys):
    """synth / convert / merge --overwrite, each SIGINTed and SIGKILLed midway (all six runs at once)."""
    argv = {
        "synth": lambda p: ["data", "synth", "--episodes", "60", "--size", "16", "--overwrite", "--out", str(p)],
        "convert": lambda p: ["data", "convert", "hdf5", str(sources["hdf5"]), str(p), "--exec-horizon", "4",
                              "--overwrite"],
        "merge": lambda p: ["data", "merge", str(sources["a"]), str(sources["b"]), "--prefix-ids", "--out", str(p),
                            "--overwrite"],
    }  # fmt: skip
    olds = {(c, k): tmp_path / c / k / "old" for c in argv for k in ("SIGINT", "SIGKILL")}
    for p in olds.values():
        shutil.copytree(tiny_rollouts, p)
    interrupted(lambda ck, p: argv[ck[0]](p), olds, "shard-000000.tar")
    # the next run replaces the (still whole) old data set and removes the killed run's temp directory
    old = olds[("synth", "SIGKILL")]
    assert cli_main(["data", "synth", "--episodes", "2", "--size", "16", "--overwrite", "--out", str(old)]) == 0
    from foresight_pl.data.shards import read_index

    assert len(read_index(old).episodes) == 2 and not stages(old)
    assert sorted(p.name for p in old.iterdir()) == ["index.json", "shard-000000.tar"]
    # a merge that fails midway (the same episode ids twice) leaves the old data set too
    old = olds[("merge", "SIGINT")]
    before = digest(old)
    line = refused(["data", "merge", str(tiny_rollouts), str(tiny_rollouts), "--out", str(old), "--overwrite"], capsys)
    assert "--prefix-ids" in line and digest(old) == before and not stages(old)


def test_overwrite_refuses_a_directory_holding_files_it_did_not_write(tiny_rollouts, tmp_path, capsys):
    old = tmp_path / "old"
    shutil.copytree(tiny_rollouts, old)
    (old / "notes.txt").write_text("the user's own notes")
    before = digest(old)
    line = refused(["data", "synth", "--episodes", "2", "--size", "16", "--overwrite", "--out", str(old)], capsys)
    assert "notes.txt" in line and "nothing was changed" in line and digest(old) == before


def test_extract_into_a_rollout_directory_is_refused_untouched(tiny_rollouts, tmp_path, capsys):
    rollouts = tmp_path / "rollouts"
    shutil.copytree(tiny_rollouts, rollouts)
    before = digest(rollouts)
    argv = ["extract", "--config", str(ROOT / "configs/extract/tiny.yaml"), f"--data.shards={tiny_rollouts}",
            f"--trainer.callbacks.init_args.out_dir={rollouts}", "--trainer.enable_progress_bar=false"]  # fmt: skip
    line = refused(argv, capsys)
    assert "another kind of data set" in line and "'foresight-rollouts'" in line and digest(rollouts) == before


# ------------------------------------------------------------------------------------------- deploy
DEPLOY_CONFIG = """alphas: [0.2, 0.5]
band_scheme: jackknife
methods:
  - head: binned_linear
    features: predicted
    head_args: {num_bins: 4}
    detector: {batch_size: 4096, max_epochs: 3, patience: 2, cross_fit: 4, module_args: {optimizer: lbfgs}}
detector: {num_threads: 1}
"""


def _deploy_argv(tmp_path: Path, features: Path, out: Path) -> list[str]:
    config = tmp_path / "deploy.yaml"
    config.write_text(DEPLOY_CONFIG)
    return ["deploy", "--config", str(config), "--features", str(features), "--output_dir", str(out),
            "--method", "binned_linear/predicted"]  # fmt: skip


def _previous_deployment(path: Path) -> Path:
    """A directory as an earlier `foresight deploy` left it (recognised by its deploy.json)."""
    (path / "member0").mkdir(parents=True)
    (path / "member0" / "best.ckpt").write_bytes(b"an earlier member")
    (path / "bands.json").write_text('{"an": "earlier band"}\n')
    (path / "deploy.json").write_text(json.dumps({"format": "foresight-deployment", "members": []}) + "\n")
    return path


def test_deploy_refuses_a_users_directory_and_its_own_features_untouched(feature_set, tmp_path, capsys):
    features, _ = feature_set("deploy_guard", num_episodes=12, dim=4, seed=0)
    user = tmp_path / "mine"
    user.mkdir()
    (user / "thesis.tex").write_text("months of work")
    for out in (user, features, features.parent):
        before = digest(out)
        line = refused(_deploy_argv(tmp_path, features, out), capsys)
        assert "nothing was changed" in line and digest(out) == before, line


def test_deploy_keeps_the_previous_deployment_through_sigint_and_sigkill(feature_set, tmp_path):
    features, _ = feature_set("deploy_kill", num_episodes=40, dim=6, seed=0)
    olds = {("deploy", k): _previous_deployment(tmp_path / k / "out") for k in ("SIGINT", "SIGKILL")}
    interrupted(lambda _, p: _deploy_argv(p.parent, features, p), olds, "member0")
