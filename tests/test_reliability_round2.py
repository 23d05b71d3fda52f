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


def _default_sigint() -> None:
    """In the child before exec: SIGINT back to its default, so Python installs its KeyboardInterrupt handler
    (a pytest-xdist worker ignores SIGINT, and an ignored signal stays ignored across exec)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def interrupted(argv_for, olds: dict[tuple[str, str], Path], started: str) -> None:
    """Run the console script `argv_for(key, old)` for every (command, signal) key at once, each on its own copy
    of the old output, and send the signal once its temp directory holds `started`: each copy is byte-identical
    afterwards; a SIGINTed run removed its temp directory, a SIGKILLed one left it beside."""
    before = {k: digest(p) for k, p in olds.items()}
    procs = {
        k: subprocess.Popen(
            [EXE, *argv_for(k, p)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            preexec_fn=_default_sigint,
        )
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
    """What the replacing commands read: two 15-episode rollout sets at 16 px and a 24-demo HDF5 file (enough
    that each run is still writing well after its first shard appears)."""
    from foresight_pl.data.synthetic import write_synthetic
    from foresight_pl.testing.robot_formats import write_hdf5

    root = tmp_path_factory.mktemp("sources")
    for name, seed in (("a", 1), ("b", 2)):
        write_synthetic(root / name, num_episodes=15, seed=seed, size=16, max_calls_per_shard=200)
    write_hdf5(root / "src.hdf5", lengths=(40,) * 24, size=(32, 32))
    return {"a": root / "a", "b": root / "b", "hdf5": root / "src.hdf5"}


def test_overwrite_keeps_the_old_data_set_through_sigint_and_sigkill(sources, tiny_rollouts, tmp_path, capsys):
    """synth / convert / merge --overwrite, each SIGINTed and SIGKILLed midway (all six runs at once)."""
    argv = {
        "synth": lambda p: ["data", "synth", "--episodes", "30", "--size", "16", "--overwrite", "--out", str(p)],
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
    head_kwargs: {num_bins: 4}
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
    features, _ = feature_set("deploy_kill", num_episodes=24, dim=4, seed=0)
    olds = {("deploy", k): _previous_deployment(tmp_path / k / "out") for k in ("SIGINT", "SIGKILL")}
    interrupted(lambda _, p: _deploy_argv(p.parent, features, p), olds, "member0")


# ------------------------------------------------------------------------------------------- labels
TOP = "observation.images.top"


@pytest.fixture(scope="module")
def lerobot_sets(tmp_path_factory) -> dict[str, Path]:
    """Two-episode LeRobot v2.1 sets (one camera, 8 and 9 frames): labelled by next.success / next.reward."""
    pytest.importorskip("pyarrow")
    pytest.importorskip("av")
    from foresight_pl.testing.robot_formats import write_lerobot

    root = tmp_path_factory.mktemp("lerobot_labels")
    for label in ("success", "reward"):
        write_lerobot(root / label, version="v2.1", lengths=(8, 9), cameras=(TOP,), label=label)
    return {"success": root / "success", "reward": root / "reward"}


def _patched(src: Path, tmp_path: Path, column: str, values) -> Path:
    """A copy of a v2.1 set whose episode 0 rows hold `values` in `column` (written by pyarrow as given)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    root = tmp_path / f"patched_{column.replace('.', '_')}"
    shutil.copytree(src, root)
    file = root / "data/chunk-000/episode_000000.parquet"
    table = pq.read_table(file).to_pydict()
    table[column] = values(table[column])
    pq.write_table(pa.table(table), file)
    return root


def _convert_error(root: Path, tmp_path: Path, capsys, *extra: str) -> str:
    out = tmp_path / "out"
    argv = ["data", "convert", "lerobot", str(root), str(out), "--exec-horizon", "2", "--no-progress", *extra]
    line = refused(argv, capsys)
    assert not out.exists(), "a refused conversion wrote output"
    return line


@pytest.mark.parametrize(
    ("label", "column", "values", "expect"),
    [
        ("reward", "next.reward", lambda v: [float("nan")] * len(v), "episode 0: next.reward: expected finite rewards"),
        ("success", "next.success", lambda v: ["False"] * len(v), "episode 0: next.success: expected booleans"),
        ("success", "next.success", lambda v: [None] * len(v), "episode 0: no label: next.success is null in all 8"),
        ("success", "frame_index", lambda v: [0, 1, 2, 2, 4, 5, 6, 7], "episode 0: frame_index: 2 appears more"),
    ],
    ids=["nan_reward", "string_false", "all_null_success", "duplicate_frame_index"],
)
def test_lerobot_labels_are_never_guessed(lerobot_sets, tmp_path, capsys, label, column, values, expect):
    line = _convert_error(_patched(lerobot_sets[label], tmp_path, column, values), tmp_path, capsys)
    assert expect in line, line


def test_lerobot_all_null_success_takes_an_explicit_default(lerobot_sets, tmp_path):
    from foresight_pl.data.shards import read_index

    root = _patched(lerobot_sets["success"], tmp_path, "next.success", lambda v: [None] * len(v))
    out = tmp_path / "out"
    argv = ["data", "convert", "lerobot", str(root), str(out), "--exec-horizon", "2", "--no-progress",
            "--default-label", "failure"]  # fmt: skip
    assert cli_main(argv) == 0
    index = read_index(out)
    # episode 0 has no recorded flag (the default); episode 1 keeps its own (the writer's episode 1 fails)
    assert [(e.label, e.extra["label_source"]) for e in index.episodes] == [(1, "default"), (1, "next.success")]


def test_lerobot_task_as_a_plain_string_is_one_task_and_a_non_string_is_an_error(lerobot_sets, tmp_path, capsys):
    from foresight_pl.data.shards import read_index

    root = tmp_path / "tasks"
    shutil.copytree(lerobot_sets["success"], root)
    meta = root / "meta/episodes.jsonl"
    rows = [json.loads(line) for line in meta.read_text().splitlines()]
    rows[0]["tasks"] = "pick the cube"
    meta.write_text("".join(json.dumps(r) + "\n" for r in rows))
    out = tmp_path / "ok"
    assert cli_main(["data", "convert", "lerobot", str(root), str(out), "--exec-horizon", "2", "--no-progress"]) == 0
    assert read_index(out).episodes[0].task == "pick the cube"  # not "p; i; c; k; ..."
    rows[0]["tasks"] = [3]
    meta.write_text("".join(json.dumps(r) + "\n" for r in rows))
    line = _convert_error(root, tmp_path, capsys)
    assert "episodes.jsonl: line 1: tasks: expected a list of strings, found list [3]" in line, line


@pytest.mark.parametrize(
    ("change", "expect"),
    [
        (lambda g: g["rewards"].__setitem__(slice(None), float("nan")), "data/demo_0: rewards: expected finite"),
        (lambda g: g.attrs.__setitem__("success", "False"), "data/demo_0: success attribute: expected booleans"),
    ],
    ids=["nan_rewards", "string_success"],
)
def test_hdf5_labels_are_never_guessed(tmp_path, capsys, change, expect):
    h5py = pytest.importorskip("h5py")
    from foresight_pl.testing.robot_formats import write_hdf5

    src = tmp_path / "d.hdf5"
    write_hdf5(src, lengths=(8, 9), size=(16, 16))
    with h5py.File(src, "r+") as f:
        change(f["data/demo_0"])
    out = tmp_path / "out"
    line = refused(["data", "convert", "hdf5", str(src), str(out), "--exec-horizon", "2", "--no-progress"], capsys)
    assert expect in line and not out.exists(), line


def test_label_words_and_booleans_map_to_the_documented_labels():
    """1 = failure, 0 = success; true/false read as "succeeded?" (docs/data.md)."""
    from foresight_pl.data.convert.common import parse_label, success_flag

    assert [parse_label(v, "x") for v in (True, False, 0, 1)] == [0, 1, 0, 1]
    words = ["true", "FALSE", "success", "failure", "ok", "fail", " 0 ", "1"]
    assert [parse_label(v, "x") for v in words] == [0, 1, 0, 1, 0, 1, 0, 1]
    assert success_flag([None, False, True], "x", "k") is True and success_flag([0, None], "x", "k") is False
    assert success_flag([None, None], "x", "k") is None


# ------------------------------------------------------------------------------------------- monitor
@pytest.fixture(scope="module")
def detector_ckpt(tmp_path_factory) -> Path:
    """A detector `foresight fit` trained 2 epochs on synthetic predicted features (bands inside)."""
    from types import SimpleNamespace

    from foresight_pl.data.splits import make_splits
    from foresight_pl.detectors.synthetic import write_synthetic_features

    root = tmp_path_factory.mktemp("det")
    fi = write_synthetic_features(root / "f", 48, 8, seed=0, min_calls=5, max_calls=7)
    make_splits(SimpleNamespace(episodes=fi.episodes, dataset="synthetic"), seed=0).to_path(root / "f")
    argv = ["fit", "--config", str(ROOT / "configs/detector/mlp.yaml"), f"--data.features_dir={root / 'f'}",
            "--trainer.max_epochs=2", f"--trainer.default_root_dir={root}", "--trainer.logger=false",
            "--trainer.enable_progress_bar=false"]  # fmt: skip
    assert cli_main(argv) == 0
    (best,) = root.rglob("best.ckpt")
    return best


def test_monitor_refuses_an_infinite_band_other_features_and_another_predictor(
    detector_ckpt, tiny_predictor_checkpoint, tmp_path
):
    import torch

    from foresight_pl.errors import ConfigError
    from foresight_pl.features.shards import checkpoint_hash
    from foresight_pl.monitor.failure_monitor import FailureMonitor

    ckpt = torch.load(detector_ckpt, weights_only=True)
    bands = ckpt["foresight_bands"]
    # the detector records what it reads, in the checkpoint and in its bands
    assert ckpt["foresight_features"]["feature_kind"] == bands["feature_kind"] == "predicted"
    assert ckpt["foresight_features"]["backbone"] == bands["features_backbone"] != {}
    n = next(b["n_score"] for b in bands["bands"] if b["alpha"] == 0.02)
    with pytest.raises(ConfigError, match=rf"α = 0.02 is infinite .*{n} calibration score.*= {1 / (n + 1):.4f}"):
        FailureMonitor.from_checkpoints(tiny_predictor_checkpoint, detector_ckpt, alpha=0.02)
    # a bands file that names another feature kind does not override the detector's
    other = tmp_path / "bands.json"
    other.write_text(json.dumps({**bands, "feature_kind": "hidden"}))
    with pytest.raises(ConfigError, match=r"trained on 'predicted' features, but the bands file says 'hidden'"):
        FailureMonitor.from_checkpoints(tiny_predictor_checkpoint, detector_ckpt, alpha=0.5, bands=other)
    with pytest.raises(ConfigError, match=r"trained on 'predicted' features, but feature_kind says 'hidden'"):
        FailureMonitor.from_checkpoints(tiny_predictor_checkpoint, detector_ckpt, alpha=0.5, feature_kind="hidden")
    # features made by another predictor checkpoint than the one the monitor is given
    made_by = {"path": "/elsewhere/last.ckpt", "sha256_16": "0123456789abcdef"}
    ckpt["foresight_features"]["backbone"]["predictor_checkpoint"] = made_by
    torch.save(ckpt, tmp_path / "det.ckpt")
    now = checkpoint_hash(tiny_predictor_checkpoint)
    with pytest.raises(ConfigError, match=rf"predictor checkpoint sha256 0123456789abcdef .*given sha256 {now}"):
        FailureMonitor.from_checkpoints(tiny_predictor_checkpoint, tmp_path / "det.ckpt", alpha=0.5)


# ------------------------------------------------------------------------------------------- converters: one line
def _info(**change):
    def edit(root: Path) -> None:
        file = root / "meta/info.json"
        file.write_text(json.dumps({**json.loads(file.read_text()), **change}))

    return edit


def _ragged_action(root: Path) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    file = root / "data/chunk-000/episode_000000.parquet"
    table = pq.read_table(file).to_pydict()
    table["action"][3] = table["action"][3][:-1]
    pq.write_table(pa.table(table), file)


LEROBOT_BAD = {
    "fps_0": (_info(fps=0), "info.json: fps: expected a positive number"),
    "info_a_list": (lambda r: (r / "meta/info.json").write_text("[1, 2]"), "info.json: expected a JSON object"),
    "chunks_size_0": (_info(chunks_size=0), "info.json: chunks_size: expected a positive integer"),
    "features_a_list": (_info(features=[]), "info.json: features: expected an object"),
    "unknown_placeholder": (_info(data_path="data/{nope}.parquet"), "data_path: cannot fill 'data/{nope}.parquet'"),
    "corrupt_parquet": (
        lambda r: (r / "data/chunk-000/episode_000000.parquet").write_bytes(b"PAR1 not really"),
        "episode_000000.parquet: not a readable parquet file",
    ),
    "ragged_action": (_ragged_action, "episode 0: action: expected one numeric row of the same length per frame"),
    "tasks_not_json": (lambda r: (r / "meta/tasks.jsonl").write_text("{oops\n"), "tasks.jsonl: line 1: expected"),
}


@pytest.mark.parametrize("case", list(LEROBOT_BAD))
def test_lerobot_source_faults_are_one_line(lerobot_sets, tmp_path, capsys, case):
    edit, expect = LEROBOT_BAD[case]
    root = tmp_path / "src"
    shutil.copytree(lerobot_sets["success"], root)
    edit(root)
    line = _convert_error(root, tmp_path, capsys)
    assert expect in line, line


def _h5_edit(fn):
    def edit(file: Path) -> None:
        import h5py

        with h5py.File(file, "r+") as f:
            fn(f)

    return edit


HDF5_BAD = {
    "no_data_group": (_h5_edit(lambda f: f.__delitem__("data")), "no 'data' group"),
    "no_obs": (_h5_edit(lambda f: f.__delitem__("data/demo_0/obs")), "data/demo_0: expected 'actions' and 'obs'"),
    "demo_a_dataset": (
        _h5_edit(lambda f: (f.__delitem__("data/demo_0"), f.create_dataset("data/demo_0", data=[1.0]))),
        "data/demo_0: expected 'actions' and 'obs'",
    ),
}


@pytest.mark.parametrize("case", list(HDF5_BAD))
def test_hdf5_source_faults_are_one_line(tmp_path, capsys, case):
    pytest.importorskip("h5py")
    from foresight_pl.testing.robot_formats import write_hdf5

    edit, expect = HDF5_BAD[case]
    src = tmp_path / "d.hdf5"
    write_hdf5(src, lengths=(8, 9), size=(16, 16))
    edit(src)
    out = tmp_path / "out"
    line = refused(["data", "convert", "hdf5", str(src), str(out), "--exec-horizon", "2", "--no-progress"], capsys)
    assert expect in line and not out.exists(), line


# ------------------------------------------------------------------------------------------- one line, elsewhere
@pytest.mark.parametrize(
    ("argv", "expect"),
    [
        (["fit", "--config", "/nonexistent/x.yaml"], 'fit: Parser key "config": File does not exist'),
        (["fit", "--config", str(ROOT / "configs/detector/mlp.yaml"), "--bogus", "1"], "unrecognized arguments"),
        (["data", "synth", "--out", "x", "--episodes", "abc"], "Parser key \"episodes\": Expected a <class 'int'>"),
    ],
    ids=["missing_config", "unknown_key", "wrong_type"],
)
def test_parser_errors_are_one_line_without_the_usage(argv, expect, capsys):
    assert cli_main(argv) == 2
    err = capsys.readouterr().err
    assert [line for line in err.splitlines() if line.strip()] == [line := one_line(err)], err[-2000:]
    assert expect in line and "--help" in line and "usage:" not in err


def one_line(err: str) -> str:
    (line,) = [x for x in err.splitlines() if x.startswith("foresight: error:")]
    return line


def test_the_error_line_starts_its_own_line_after_a_progress_bar(tiny_rollouts, tmp_path, capsys):
    # a progress bar open when the error is raised is closed first, so `^foresight: error:` matches
    line = refused(["data", "merge", str(tiny_rollouts), str(tiny_rollouts), "--out", str(tmp_path / "m")], capsys)
    assert "--prefix-ids" in line


def test_bands_file_that_is_not_an_object_is_a_data_error(tmp_path):
    from foresight_pl.conformal.callback import load_bands
    from foresight_pl.errors import DataError

    for text, expect in (("[1, 2]", "expected a JSON object"), ("{oops", "not valid JSON"),
                         ('{"format": "foresight-bands", "bands": 3}', "bands: expected a list")):  # fmt: skip
        (tmp_path / "bands.json").write_text(text)
        with pytest.raises(DataError, match=expect):
            load_bands(tmp_path / "bands.json")


def test_device_cuda_without_a_gpu_is_one_line(tiny_rollouts, tmp_path, capsys):
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has a GPU")
    argv = ["monitor", "replay", "--predictor", str(tmp_path / "p.ckpt"), "--detector", str(tmp_path / "d.ckpt"),
            "--shards", str(tiny_rollouts), "--episode", "ep00000", "--device", "cuda"]  # fmt: skip
    assert "--device cuda: this machine has 0 CUDA device(s)" in refused(argv, capsys)


def _huge_member_tar(path: Path) -> None:
    """A tar whose one header declares 2^62 data bytes (GNU base-256 size) and holds 1 KiB."""
    header = bytearray(512)
    header[:5] = b"a.bin"
    header[100:108] = b"0000644\0"
    header[108:116] = header[116:124] = b"0000000\0"
    header[124:136] = bytes([0x80]) + (2**62).to_bytes(11, "big")
    header[136:148] = b"00000000000\0"
    header[156:157] = b"0"
    header[257:263] = b"ustar\0"
    header[148:156] = b" " * 8
    header[148:156] = f"{sum(header):06o}\0 ".encode()
    path.write_bytes(bytes(header) + bytes(1024))


def test_tar_header_declaring_2_62_bytes_is_refused_before_any_allocation(tiny_rollouts, tmp_path, capsys):
    from foresight_pl.data.tario import TarFormatError, iter_tar_members

    _huge_member_tar(tmp_path / "huge.tar")
    with pytest.raises(TarFormatError, match=r"a.bin is cut off: 1024 of 4611686018427387904 data bytes present"):
        list(iter_tar_members(tmp_path / "huge.tar"))
    data = tmp_path / "data"
    shutil.copytree(tiny_rollouts, data)
    _huge_member_tar(data / "shard-000000.tar")
    assert cli_main(["data", "validate", str(data)]) == 2
    out, err = capsys.readouterr()
    assert "problem(s)" in one_line(err) and "Traceback" not in err
    assert "4611686018427387904 data bytes" in out  # validate lists each problem on stdout


@pytest.mark.parametrize(
    ("head_args", "detector", "expect"),
    [
        ("{bogus: 1}", "{max_epochs: 1}", "head_kwargs: unknown key 'bogus'. Expected one of ['dropout', 'hidden_dim'"),
        ("{hidden_dim: 4}", "{max_epochs: 1, lr: .nan}", "model.lr must be finite and > 0"),
        ("{hidden_dim: 4}", "{max_epochs: 1, num_workers: -1}", "data.num_workers: expected a non-negative integer"),
    ],
    ids=["bad_head_kwargs", "lr_nan", "negative_num_workers"],
)
def test_evaluate_config_faults_are_one_line(feature_set, tmp_path, capsys, head_args, detector, expect):
    features, splits = feature_set("eval_faults", num_episodes=24, dim=4, seed=0)
    shutil.copy(splits, features / "splits.json")
    config = tmp_path / "eval.yaml"
    config.write_text(
        f"alphas: [0.5]\nmethods:\n  - head: mlp\n    features: predicted\n    head_kwargs: {head_args}\n"
        f"    detector: {detector}\ndetector: {{num_threads: 1}}\n"
    )
    argv = ["evaluate", "--config", str(config), "--features", str(features), "--output_dir", str(tmp_path / "o")]
    assert expect in refused(argv, capsys)


# ------------------------------------------------------------------------------------------- code from files
def test_a_checkpoint_naming_an_unregistered_class_is_refused_before_it_is_imported(
    tiny_predictor_checkpoint, tmp_path, monkeypatch
):
    import torch

    from foresight_pl.errors import CheckpointError
    from foresight_pl.features.extraction import backbone_from_predictor_checkpoint
    from foresight_pl.monitor.failure_monitor import load_backbone

    good = torch.load(tiny_predictor_checkpoint, weights_only=True)
    bad = tmp_path / "this.ckpt"  # importing `this` runs its code (it prints the Zen of Python)
    torch.save({**good, "hyper_parameters": {**good["hyper_parameters"], "backbone": {"class_path": "this.X"}}}, bad)
    monkeypatch.delitem(sys.modules, "this", raising=False)
    for load in (load_backbone, backbone_from_predictor_checkpoint):
        with pytest.raises(CheckpointError, match=r"records the class_path 'this.X', which is not a registered plugin"):
            load(bad)
        assert "this" not in sys.modules, f"{load.__name__} imported what the checkpoint names"
    # the registered backbone of a real checkpoint passes; the explicit opt-in imports (and then fails on X)
    assert load_backbone(tiny_predictor_checkpoint) is not None
    monkeypatch.setenv("FORESIGHT_ALLOW_IMPORT", "1")
    from foresight_pl.errors import ForesightError

    with pytest.raises(ForesightError, match=r"this.*X"):  # `this` has no class X: imported, then refused
        load_backbone(bad)
    assert "this" in sys.modules


# ------------------------------------------------------------------------------------------- deadlines
@pytest.fixture
def endless_server():
    """An HTTP server whose every GET body never ends (no Content-Length): /slow trickles 64 bytes per 20 ms,
    /fast streams 64 KiB pieces as fast as the socket takes them."""
    import threading
    from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

    class Endless(BaseHTTPRequestHandler):
        def do_GET(self):
            self.send_response(200)
            self.end_headers()
            piece, pause = (b"x" * 64, 0.02) if self.path.startswith("/slow") else (b"y" * 65536, 0.0)
            try:
                for _ in range(100_000):
                    self.wfile.write(piece)
                    self.wfile.flush()
                    time.sleep(pause)
            except (BrokenPipeError, ConnectionResetError):
                pass

        def log_message(self, *args):
            pass

    server = ThreadingHTTPServer(("127.0.0.1", 0), Endless)
    server.daemon_threads = True
    threading.Thread(target=server.serve_forever, daemon=True).start()
    yield f"http://127.0.0.1:{server.server_address[1]}"
    server.shutdown()


def test_a_trickling_or_endless_remote_file_is_cut_off(endless_server, monkeypatch):
    from foresight_pl.data import remote

    monkeypatch.setattr(remote, "HTTP_DEADLINE_S", 0.5)
    start = time.monotonic()
    with pytest.raises(OSError, match=r"slow/index.json: not read within the 0.5 s deadline"):
        remote.read_bytes(f"{endless_server}/slow/index.json")
    assert time.monotonic() - start < 10
    monkeypatch.setattr(remote, "HTTP_DEADLINE_S", 60.0)
    monkeypatch.setattr(remote, "HTTP_MAX_BYTES", 1_000_000)
    with pytest.raises(OSError, match=r"fast/shard-000000.tar: the body is longer than its limit of 1000000 bytes"):
        remote.read_bytes(f"{endless_server}/fast/shard-000000.tar")


# ------------------------------------------------------------------------------------------- strengthened checks
def test_split_band_set_sizes_and_mean_by_hand():
    """n = 10 successes at split_fraction 0.37: set A holds int(3.7) = 3 (not round(3.7) = 4), set B 7; without
    shuffling set A is the first three trajectories, so μ_t is their mean and q̂ the k-th of 7 scores."""
    import numpy as np

    from foresight_pl.conformal.functional import fit_band

    rng = np.random.default_rng(3)
    scores = rng.uniform(0, 1, size=(10, 6))
    band = fit_band(list(scores), 0.25, split_fraction=0.37, shuffle=False, modulation="std")
    assert (band.n_mean, band.n_score) == (3, 7)
    np.testing.assert_allclose(band.mu, scores[:3].mean(axis=0), atol=1e-12)
    sigma = scores[:3].std(axis=0, ddof=1) + 1e-8  # sample std plus the documented 1e-8 floor
    np.testing.assert_allclose(band.sigma, sigma, rtol=1e-9)
    r = ((scores[3:] - band.mu) / band.sigma).max(axis=1)  # one-sided sup-norm nonconformity per trajectory
    k = int(np.ceil((7 + 1) * (1 - 0.25)))  # 6th smallest of 7
    assert band.q_hat == pytest.approx(np.sort(r)[k - 1], abs=1e-12)


def test_sim_overwrite_swaps_the_data_set_and_its_wrist_camera_whole(tmp_path):
    pytest.importorskip("pybullet")
    from foresight_pl.data.shards import read_index
    from foresight_pl.data.sim.generate import write_sim
    from foresight_pl.data.sim.perturb import Levels
    from foresight_pl.data.sim.rollout import SimConfig

    cfg = SimConfig(task="upright", n=1, size=16, wrist=True, levels=Levels(prob=0.0)).check()
    out = tmp_path / "sim"
    write_sim(out, cfg, 1, seed=0, progress=False)
    first = digest(out)
    write_sim(out, cfg, 2, seed=1, overwrite=True, progress=False)  # the old set (and its wrist/) replaced whole
    assert [len(read_index(p).episodes) for p in (out, out / "wrist")] == [2, 2]
    assert not stages(out) and not stages(out / "wrist") and not (out / ".sim-parts").exists()
    assert digest(out) != first and json.loads((out / "sim_settings.json").read_text())["seed"] == 1
