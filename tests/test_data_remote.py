"""Shard directories by URL: a local HTTP server on 127.0.0.1 (started here, stopped after) and fsspec memory://."""

from __future__ import annotations

import functools
import shutil
import threading
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("av", reason="extra foresight-pl[lerobot] is part of the test install")

from foresight_pl.cli import main as foresight_main
from foresight_pl.data.convert.lerobot import LeRobotOptions, convert_lerobot
from foresight_pl.data.inspection import inspect_dataset
from foresight_pl.data.schema import ShardIndex
from foresight_pl.data.shards import iter_episodes, read_index
from foresight_pl.data.splits import make_splits
from foresight_pl.data.validate import validate_dataset
from foresight_pl.errors import DataError
from foresight_pl.testing.robot_formats import write_lerobot

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


class _QuietHandler(SimpleHTTPRequestHandler):
    def log_message(self, format, *args):  # keep the test output clean
        pass


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    """(local root, URL of the same root): converted LeRobot v3.0 rollouts behind a loopback HTTP server."""
    root = tmp_path_factory.mktemp("served")
    write_lerobot(root / "src", version="v3.0", lengths=(12, 10, 14, 11, 13, 12, 10, 11), cameras=("cam.top",))
    opts = LeRobotOptions(exec_horizon=2, chunk_len=4, progress=False)
    # two episodes per shard: several shards, so a reader must walk the index
    convert_lerobot(root / "src", root / "rollouts", opts, max_calls_per_shard=12)
    make_splits(read_index(root / "rollouts")).to_path(root / "rollouts")
    server = ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(_QuietHandler, directory=str(root)))
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield root, f"http://127.0.0.1:{server.server_address[1]}"
    finally:
        server.shutdown()
        server.server_close()
        thread.join(timeout=10)


def test_validate_inspect_and_read_by_url(served, capsys):
    root, base = served
    url = f"{base}/rollouts"
    local, remote = validate_dataset(root / "rollouts"), validate_dataset(url)
    assert remote.ok, remote.problems
    assert (remote.num_shards, remote.num_episodes, remote.num_calls) == (
        local.num_shards, local.num_episodes, local.num_calls)  # fmt: skip
    assert local.num_shards == 4
    assert inspect_dataset(url)["calls"] == inspect_dataset(root / "rollouts")["calls"]
    for a, b in zip(iter_episodes(url), iter_episodes(root / "rollouts"), strict=True):
        assert a.episode_id == b.episode_id
        np.testing.assert_array_equal(a.frames, b.frames)
        np.testing.assert_array_equal(a.chunks, b.chunks)
    assert foresight_main(["data", "validate", url]) == 0
    assert "ok:" in capsys.readouterr().out


def test_truncated_remote_shard_is_reported_as_a_local_one(served):
    root, base = served
    cut = root / "cut"
    shutil.copytree(root / "rollouts", cut)
    shard = cut / read_index(cut).shards[1].name
    data = shard.read_bytes()
    shard.write_bytes(data[: len(data) // 2 + 300])
    local, remote = validate_dataset(cut), validate_dataset(f"{base}/cut")
    assert not local.ok and any("truncated or corrupt tar" in str(p) for p in local.problems)
    assert [str(p) for p in remote.problems] == [str(p) for p in local.problems]
    with pytest.raises(DataError, match=r"shard shard-000001.tar: truncated or corrupt tar after key"):
        list(iter_episodes(f"{base}/cut"))


def test_missing_remote_directory_is_a_clear_error(served):
    _, base = served
    with pytest.raises(DataError, match=r"/nothing/index.json: no index.json"):
        ShardIndex.from_path(f"{base}/nothing")
    report = validate_dataset(f"{base}/nothing")
    assert not report.ok and "no index.json" in str(report.problems[0])


def test_fit_and_extract_by_url_with_auto_dims(served, tmp_path, one_thread):
    root, base = served
    url = f"{base}/rollouts"
    runs = tmp_path / "runs"
    fit = ["fit", "--config", str(CONFIGS / "predictor" / "auto.yaml"), f"--data.init_args.shards={url}",
           "--trainer.max_epochs=1", f"--trainer.default_root_dir={runs}",
           f"--trainer.logger.init_args.save_dir={runs}",
           f"--trainer.callbacks.init_args.dirpath={runs / 'checkpoints'}"]  # fmt: skip
    assert foresight_main(fit) in (0, None)
    import torch

    ckpt = runs / "checkpoints" / "last.ckpt"
    hparams = torch.load(ckpt, map_location="cpu", weights_only=False)["hyper_parameters"]
    backbone = hparams["backbone"]
    args = backbone.init_args if hasattr(backbone, "init_args") else backbone["init_args"]
    # 7-D actions, chunks of 4, 5-D states, 48x64 frames -> the short side 48, all from index.json
    assert (args["action_dim"], args["chunk_len"], args["state_dim"], args["img_size"]) == (7, 4, 5, 48)
    features = root / "features"  # under the served root: the detector's data module then reads it by URL
    extract = ["extract", "--config", str(CONFIGS / "extract" / "auto.yaml"), f"--data.init_args.shards={url}",
               f"--model.init_args.predictor_checkpoint={ckpt}",
               f"--trainer.callbacks.init_args.out_dir={features}"]  # fmt: skip
    assert foresight_main(extract) in (0, None)
    assert (features / "index.json").is_file()
    from foresight_pl.detectors.datamodule import FeatureDataModule, _load_split

    # the detector's data module reads feature shards (and a split file) by URL too
    assert _load_split(f"{base}/rollouts/splits.json", 0) == _load_split(root / "rollouts" / "splits.json", 0)
    ids = [f"ep{i:06d}" for i in range(8)]  # labels alternate: even = success
    parts = {"train": ids[:4], "val": ids[4:6], "calib": ids[6:7], "test": ids[7:]}
    remote = FeatureDataModule(f"{base}/features", kind="predicted", split_episodes=parts)
    local = FeatureDataModule(str(features), kind="predicted", split_episodes=parts)
    for a, b in zip(remote.episodes("train"), local.episodes("train"), strict=True):
        assert a["episode_id"] == b["episode_id"]
        np.testing.assert_array_equal(a["x"], b["x"])


def test_any_fsspec_url_memory(served):
    fsspec = pytest.importorskip("fsspec")
    root, _ = served
    fs = fsspec.filesystem("memory")
    for f in sorted((root / "rollouts").iterdir()):
        fs.pipe(f"/fs_test/{f.name}", f.read_bytes())
    try:
        report = validate_dataset("memory://fs_test")
        assert report.ok, report.problems
        assert report.num_calls == read_index(root / "rollouts").num_calls
        fs.pipe("/fs_test/stray.tar", b"")  # listing works on fsspec stores: an unlisted tar is reported
        assert [str(p) for p in validate_dataset("memory://fs_test").problems] == [
            "shard stray.tar: tar file is not listed in index.json"
        ]
    finally:
        fs.rm("/fs_test", recursive=True)
