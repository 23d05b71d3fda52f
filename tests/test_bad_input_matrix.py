"""Bad input × command matrix: exit 2, one `foresight: error:` line, no traceback, earlier outputs unchanged.

Every case runs `foresight_pl.cli.main` in-process (the console script's code minus interpreter start-up,
~4 s a process on the shared machine); a few run through the real console script to prove the exit code
and stderr of the installed entry point. docs/reliability.md tables every case with its message.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from foresight_pl.cli import main as cli_main
from foresight_pl.data.shards import iter_raw_samples, npy_bytes, read_index
from foresight_pl.data.splits import make_splits

ROOT = Path(__file__).resolve().parents[1]
FOREIGN_KEYS = ("weights",)


class _Payload:
    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))


def digest(path: Path) -> dict[str, str]:
    """{relative path: sha256} of every file under `path`."""
    return {str(p.relative_to(path)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(path.rglob("*"))
            if p.is_file()}  # fmt: skip


class _CurrentStderr:
    """A stream that always writes to the sys.stderr of the moment (capsys swaps it per test)."""

    def write(self, text: str) -> int:
        return sys.stderr.write(text)

    def flush(self) -> None:
        sys.stderr.flush()


def _logs_to_current_stderr() -> None:
    # Log handlers made during an earlier test hold that test's (since closed) capture stream.
    loggers = [
        logging.getLogger(),
        *(v for v in logging.Logger.manager.loggerDict.values() if isinstance(v, logging.Logger)),
    ]
    for logger in loggers:
        for handler in logger.handlers:
            # only plain StreamHandlers (pytest's own capture handlers are subclasses and keep their buffers)
            if type(handler) is logging.StreamHandler and handler.stream is not sys.stdout:
                handler.stream = _CurrentStderr()


# -------------------------------------------------------------------------------------------- inputs
@pytest.fixture(scope="module")
def world(tiny_rollouts, tmp_path_factory):
    """Bad data directories, bad checkpoint files and one detector feature set, built once."""
    root = tmp_path_factory.mktemp("matrix")
    w = {"root": root, "good": tiny_rollouts}
    # -- data
    nan = root / "nan"
    shutil.copytree(tiny_rollouts, nan)
    shard = nan / read_index(nan).shards[0].name
    raw = shard.read_bytes()
    first = next(iter_raw_samples(shard))
    chunk = np.load(io.BytesIO(first["chunk.npy"]))
    chunk[0, 0] = np.nan
    shard.write_bytes(raw.replace(first["chunk.npy"], npy_bytes(chunk), 1))
    w["nan"] = nan
    missing = root / "missing_episode"
    shutil.copytree(tiny_rollouts, missing)
    index = json.loads((missing / "index.json").read_text())
    gone = index["episodes"].pop()
    sh = next(s for s in index["shards"] if s["name"] == gone["shard"])
    sh["episodes"].remove(gone["episode_id"])
    sh["num_calls"] -= gone["num_calls"]
    (missing / "index.json").write_text(json.dumps(index))
    w["missing_episode"] = missing
    empty = root / "empty_index"
    empty.mkdir()
    index = json.loads((tiny_rollouts / "index.json").read_text())
    index.update(shards=[], episodes=[])
    (empty / "index.json").write_text(json.dumps(index))
    w["empty_index"] = empty
    trunc = root / "truncated"
    shutil.copytree(tiny_rollouts, trunc)
    victim = trunc / read_index(trunc).shards[0].name
    victim.write_bytes(victim.read_bytes()[: victim.stat().st_size // 3])
    w["truncated_shard"] = trunc
    splits = make_splits(read_index(tiny_rollouts)).to_dict()
    splits["rounds"][0]["test"].append("ghost_7")
    (root / "ghost_splits.json").write_text(json.dumps(splits))
    w["ghost_splits"] = root / "ghost_splits.json"
    # -- checkpoints (what each file is: the matrix's rows)
    spec = yaml.safe_load((ROOT / "configs/predictor/tiny.yaml").read_text())["model"]["init_args"]["backbone"]
    good = {"state_dict": {"backbone.predictor.x": torch.zeros(2)}, "pytorch-lightning_version": "2.6.6",
            "hyper_parameters": {"_class_path": "foresight_pl.predictor.module.ACPredictorModule", "backbone": spec,
                                 "_instantiator": "lightning.pytorch.cli.instantiate_module"}}  # fmt: skip
    ck = root / "ckpt"
    ck.mkdir()
    torch.save(good, ck / "full.ckpt")
    data = (ck / "full.ckpt").read_bytes()
    (ck / "truncated.ckpt").write_bytes(data[: len(data) // 2])
    torch.save({k: torch.zeros(1) for k in FOREIGN_KEYS}, ck / "foreign_dict.ckpt")
    (ck / "json.ckpt").write_text(json.dumps({"state_dict": {}}))
    (ck / "text.ckpt").write_text("hello, not a checkpoint\n")
    torch.save({**good, "payload": _Payload(str(root / "PAYLOAD_RAN"))}, ck / "payload.ckpt")
    torch.save({k: v for k, v in good.items() if k != "pytorch-lightning_version"}, ck / "no_lightning_version.ckpt")
    bad_opt = json.loads(json.dumps(spec))
    bad_opt["init_args"]["bogus_option"] = 3
    torch.save(
        {**good, "hyper_parameters": {**good["hyper_parameters"], "backbone": bad_opt}}, ck / "unknown_option.ckpt"
    )
    not_bb = {"class_path": "collections.OrderedDict", "init_args": {}}
    torch.save(
        {**good, "hyper_parameters": {**good["hyper_parameters"], "backbone": not_bb}}, ck / "not_a_backbone.ckpt"
    )
    w["ckpt"] = ck
    # extract with the backbone rebuilt from the checkpoint (as docs/reproducing.md's `backbone: null`)
    (root / "no_backbone.yaml").write_text("model:\n  init_args:\n    backbone: null\n")
    w["no_backbone"] = root / "no_backbone.yaml"
    # -- detector features (for fit/validate --ckpt_path through a detector config)
    from types import SimpleNamespace

    from foresight_pl.detectors.synthetic import write_synthetic_features

    feats = root / "features"
    fi = write_synthetic_features(feats, 48, 8, seed=0, min_calls=5, max_calls=7)
    make_splits(SimpleNamespace(episodes=fi.episodes, dataset="synthetic"), seed=0).to_path(feats)
    w["features"] = feats
    return w


CKPTS = ["truncated", "foreign_dict", "json", "text", "payload", "no_lightning_version", "unknown_option",
         "not_a_backbone"]  # fmt: skip


def _cmd(command: str, w: dict, out: Path, ckpt: Path | None = None, data: Path | None = None) -> list[str]:
    run = [f"--trainer.default_root_dir={out}", "--trainer.logger=false"]
    det = ["--config", str(ROOT / "configs/detector/mlp.yaml"), f"--data.features_dir={w['features']}",
           "--trainer.enable_progress_bar=false", *run]  # fmt: skip
    pred = ["--config", str(ROOT / "configs/predictor/tiny.yaml"), f"--data.shards={data or w['good']}",
            "--data.num_workers=0", "--trainer.max_steps=1", f"--trainer.callbacks.init_args.dirpath={out}",
            *run]  # fmt: skip
    ext = ["--config", str(ROOT / "configs/extract/tiny.yaml"), f"--data.shards={data or w['good']}",
           f"--trainer.callbacks.init_args.out_dir={out}", "--trainer.enable_progress_bar=false"]  # fmt: skip
    return {
        "fit --ckpt_path": ["fit", *det, f"--ckpt_path={ckpt}"],
        "validate --ckpt_path": ["validate", *det, f"--ckpt_path={ckpt}"],
        "fit init_from": ["fit", *pred, f"--model.init_args.init_from={ckpt}"],
        "extract": [
            "extract",
            *ext,
            "--config",
            str(w["no_backbone"]),
            f"--model.init_args.predictor_checkpoint={ckpt}",
        ],
        "monitor replay": [
            "monitor",
            "replay",
            "--predictor",
            str(ckpt),
            "--detector",
            str(ckpt),
            "--shards",
            str(w["good"]),
            "--episode",
            "ep00000",
            "--figure",
            str(out / "previous.png"),
        ],
        "data validate": ["data", "validate", str(data)],
        "fit": ["fit", *pred],
        "extract data": ["extract", *ext],
        "fit splits": [
            "fit",
            "--config",
            str(ROOT / "configs/predictor/tiny.yaml"),
            f"--data.shards={w['good']}",
            f"--data.split_file={w['ghost_splits']}",
            f"--trainer.default_root_dir={out}",
            "--trainer.logger=false",
            f"--trainer.callbacks.init_args.dirpath={out}",
        ],
        "extract splits": ["extract", *ext, f"--data.splits_file={w['ghost_splits']}", "--data.round=0"],
    }[command]


# (command, checkpoint file) pairs: every checkpoint-reading command with every bad file. A plain state
# dict is a valid init_from / monitor input (only Lightning's own --ckpt_path needs the version entry), and
# init_from reads only the weights (the recorded backbone options are not used).
CKPT_CASES = [(c, f) for c in ("fit --ckpt_path", "validate --ckpt_path", "extract", "monitor replay") for f in CKPTS
              if not (c == "monitor replay" and f == "no_lightning_version")]  # fmt: skip
CKPT_CASES += [("fit init_from", f) for f in ("truncated", "foreign_dict", "json", "text", "payload")]
DATA_CASES = [(c, d) for c in ("data validate", "fit", "extract data") for d in ("missing_episode", "empty_index",
              "truncated_shard")] + [("data validate", "nan"), ("extract data", "nan")]  # fmt: skip
SPLIT_CASES = [("fit splits", "ghost"), ("extract splits", "ghost")]
EXPECT = {  # what each message must say (besides naming the file)
    "truncated": "not a complete torch checkpoint", "foreign_dict": "state_dict", "json": "not a torch checkpoint",
    "text": "not a torch checkpoint", "payload": "never unpickles", "no_lightning_version": "pytorch-lightning_version",
    "unknown_option": "", "not_a_backbone": "", "missing_episode": "not in index.json", "empty_index": "0 episodes",
    "truncated_shard": "file size expected",
    "nan": "expected finite values", "ghost": "ghost_7",
}  # fmt: skip


def _run_case(command: str, w: dict, tmp_path: Path, capsys, **kw) -> str:
    out = tmp_path / "out"
    out.mkdir()
    (out / "previous.png").write_bytes(b"an earlier figure")  # outputs that existed before the failed run
    (out / "previous.ckpt").write_bytes(b"an earlier checkpoint")
    before = digest(out)
    _logs_to_current_stderr()
    rc = cli_main(_cmd(command, w, out, **kw))
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.startswith("foresight: error:")]
    assert rc == 2 and "Traceback" not in err and len(lines) == 1, err[-3000:]
    after = digest(out)
    assert {k: after.get(k) for k in before} == before, "a failed run changed earlier outputs"
    # A run may have started (fit writes config.yaml first), but it leaves no checkpoint and no partial file.
    assert not [n for n in set(after) - set(before) if n.endswith((".ckpt", ".tmp", ".tar", ".json"))], after
    assert not (w["root"] / "PAYLOAD_RAN").exists()
    if os.environ.get("FORESIGHT_MATRIX_LOG"):  # how docs/reliability.md's message column was collected
        with open(os.environ["FORESIGHT_MATRIX_LOG"], "a") as fh:
            fh.write(json.dumps({"command": command, **{k: str(v) for k, v in kw.items()}, "message": lines[0]}) + "\n")
    return lines[0]


@pytest.mark.parametrize(("command", "case"), CKPT_CASES, ids=[f"{c}-{f}" for c, f in CKPT_CASES])
def test_bad_checkpoint(command, case, world, tmp_path, capsys):
    path = world["ckpt"] / f"{case}.ckpt"
    line = _run_case(command, world, tmp_path, capsys, ckpt=path)
    assert str(path) in line and EXPECT[case] in line, line


@pytest.mark.parametrize(
    ("command", "case"), DATA_CASES + SPLIT_CASES, ids=[f"{c}-{d}" for c, d in DATA_CASES + SPLIT_CASES]
)
def test_bad_data(command, case, world, tmp_path, capsys):
    data = world.get(case) if case != "ghost" else None
    line = _run_case(command, world, tmp_path, capsys, data=data)
    # validate lists every problem on stdout and sums them up in its one error line
    assert (EXPECT[case] if command != "data validate" else "problem(s)") in line, line


@pytest.mark.parametrize(
    ("argv", "expect"),
    [
        (lambda w: ["data", "validate", str(w["missing_episode"])], "problem(s)"),
    ],
    ids=["validate"],
)
def test_console_script(argv, expect, world):
    exe = Path(sys.executable).with_name("foresight")
    result = subprocess.run([str(exe), *argv(world)], capture_output=True, text=True, timeout=300)
    lines = [line for line in result.stderr.splitlines() if line.startswith("foresight: error:")]
    assert result.returncode == 2 and "Traceback" not in result.stderr and len(lines) == 1, result.stderr[-3000:]
    assert expect in lines[0] and not (world["root"] / "PAYLOAD_RAN").exists()
