"""Extraction state: another model's directory is refused at the start, untouched; orphans go (issue 12 #6)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from foresight_pl.cli import main as cli_main
from foresight_pl.data.shards import read_index
from foresight_pl.data.splits import make_splits

ROOT = Path(__file__).resolve().parents[1]


def dir_digest(path: Path) -> dict[str, str]:
    """{relative path: sha256} of every file under `path` (what 'unchanged' means)."""
    return {str(p.relative_to(path)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(path.rglob("*"))
            if p.is_file()}  # fmt: skip


def _extract(shards: Path, out: Path, splits: Path) -> int:
    # Only the test fold of round 0 (2 of the 6 episodes): the states are what is tested, not the maths.
    return cli_main([
        "extract", "--config", str(ROOT / "configs/extract/tiny.yaml"), f"--data.shards={shards}",
        f"--data.splits_file={splits}", "--data.round=0", "--data.parts=[test]",
        f"--trainer.callbacks.init_args.out_dir={out}", "--trainer.enable_progress_bar=false",
    ])  # fmt: skip


def test_resume_removes_orphan_temp_files_and_another_model_is_refused_untouched(tiny_rollouts, tmp_path, capsys):
    out = tmp_path / "features"
    splits = make_splits(read_index(tiny_rollouts)).to_path(tmp_path / "splits.json")
    assert _extract(tiny_rollouts, out, splits) == 0
    # An interrupted run (SIGKILL while a shard was open) leaves its half-written shard behind.
    orphan = out / "features-run000-rank00-000009.tar.tmp"
    orphan.write_bytes(b"half a shard")
    assert _extract(tiny_rollouts, out, splits) == 0
    assert not orphan.exists() and "removed 1 unfinished" in capsys.readouterr().out
    assert not list(out.glob("*.tmp"))

    # The directory now "belongs" to another predictor checkpoint (as if extracted with other weights).
    part = next(out.glob("*.part.json"))
    raw = json.loads(part.read_text())
    raw["backbone"]["predictor_checkpoint"] = {"path": "/elsewhere/other.ckpt", "sha256_16": "0123456789abcdef"}
    part.write_text(json.dumps(raw))
    before = dir_digest(out)
    capsys.readouterr()
    rc = _extract(tiny_rollouts, out, splits)
    err = capsys.readouterr().err
    errors = [line for line in err.splitlines() if line.startswith("foresight: error:")]
    assert rc == 2 and "Traceback" not in err and len(errors) == 1, err
    err = errors[0]
    assert "0123456789abcdef" in err and "none (the backbone's own weights)" in err and str(out) in err
    assert dir_digest(out) == before, "a refused run changed the feature directory"


def test_another_rollout_set_with_the_same_episode_ids_is_refused_untouched(tiny_rollouts, tmp_path, capsys):
    import shutil

    out = tmp_path / "features"
    splits = make_splits(read_index(tiny_rollouts)).to_path(tmp_path / "splits.json")
    assert _extract(tiny_rollouts, out, splits) == 0
    part = json.loads(next(out.glob("*.part.json")).read_text())
    want = hashlib.sha256((tiny_rollouts / "index.json").read_bytes()).hexdigest()[:16]
    assert part["backbone"]["rollouts"]["index_sha256_16"] == want
    # the same episode ids in another rollout set (one label changed): not resumed into the old features
    other = tmp_path / "other"
    shutil.copytree(tiny_rollouts, other)
    index = json.loads((other / "index.json").read_text())
    index["episodes"][0]["label"] = 1 - index["episodes"][0]["label"]
    (other / "index.json").write_text(json.dumps(index))
    before = dir_digest(out)
    capsys.readouterr()
    assert _extract(other, out, splits) == 2
    (line,) = [x for x in capsys.readouterr().err.splitlines() if x.startswith("foresight: error:")]
    assert "another rollout set" in line and want in line and dir_digest(out) == before, line


def test_a_second_extract_into_a_directory_being_written_is_refused(tiny_rollouts, tmp_path, capsys):
    import fcntl

    out = tmp_path / "features"
    out.mkdir()
    (out / "features-run000-rank00-000000.tar.tmp").write_bytes(b"the running extract's open shard")
    splits = make_splits(read_index(tiny_rollouts)).to_path(tmp_path / "splits.json")
    with open(out / ".extract.lock", "a+") as held:  # as the running extract holds it
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        before = dir_digest(out)
        assert _extract(tiny_rollouts, out, splits) == 2
    (line,) = [x for x in capsys.readouterr().err.splitlines() if x.startswith("foresight: error:")]
    # the loser stops before it removes the winner's open shard as an orphan
    assert "another `foresight extract` is writing into this directory" in line and dir_digest(out) == before
