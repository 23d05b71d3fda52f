"""Configuration errors knowable before training are raised in setup, before the first epoch (issue 12 #5)."""

from __future__ import annotations

from pathlib import Path

import pytest
from lightning.pytorch import Trainer
from lightning.pytorch.callbacks import ModelCheckpoint

from foresight_pl.conformal.alphas import check_alphas
from foresight_pl.conformal.callback import ConformalCalibration
from foresight_pl.detectors.datamodule import FeatureDataModule
from foresight_pl.detectors.module import FailureDetectorModule
from foresight_pl.detectors.synthetic import write_synthetic_features
from foresight_pl.errors import ConfigError, DataError


@pytest.fixture(scope="module")
def features(tmp_path_factory) -> tuple[Path, dict[str, list[str]]]:
    out = tmp_path_factory.mktemp("rel_setup_feat")
    index = write_synthetic_features(out, 16, 8, seed=0, min_calls=5, max_calls=7)
    ok = [e.episode_id for e in index.episodes if e.label == 0]
    bad = [e.episode_id for e in index.episodes if e.label == 1]
    split = {"train": ok[:3] + bad[:3], "val": ok[3:5] + bad[3:5], "calib": bad[5:7], "test": ok[5:6] + bad[7:8]}
    return out, split


def test_calibration_split_without_successes_fails_before_the_first_epoch(features, tmp_path):
    root, split = features
    module = FailureDetectorModule(head="mlp", head_kwargs={"hidden_dim": 8})
    dm = FeatureDataModule(str(root), split_episodes=split, kind="predicted", batch_size=4)
    ckpt = ModelCheckpoint(dirpath=tmp_path, filename="best", monitor="val/auroc", mode="max")
    trainer = Trainer(max_epochs=3, accelerator="cpu", logger=False, enable_progress_bar=False,
                      enable_model_summary=False, num_sanity_val_steps=0, default_root_dir=tmp_path,
                      callbacks=[ckpt, ConformalCalibration(alphas=[0.1])])  # fmt: skip
    with pytest.raises(DataError) as err:
        trainer.fit(module, datamodule=dm)
    assert "found none among 2 episodes, all failures" in str(err.value) and "before training" in str(err.value)
    assert trainer.global_step == 0 and not list(tmp_path.glob("*.ckpt")), "training ran before the check"


def test_empty_calibration_split_fails_before_the_first_epoch(features, tmp_path):
    root, split = features
    module = FailureDetectorModule(head="mlp", head_kwargs={"hidden_dim": 8})
    dm = FeatureDataModule(str(root), split_episodes={**split, "calib": []}, kind="predicted", batch_size=4)
    trainer = Trainer(max_epochs=2, accelerator="cpu", logger=False, enable_progress_bar=False,
                      enable_model_summary=False, num_sanity_val_steps=0, default_root_dir=tmp_path,
                      enable_checkpointing=False, callbacks=[ConformalCalibration(alphas=[0.1])])  # fmt: skip
    with pytest.raises(DataError, match="the split is empty"):
        trainer.fit(module, datamodule=dm)
    assert trainer.global_step == 0


def test_alphas_closer_than_the_lookup_tolerance_are_duplicates():
    with pytest.raises(ConfigError, match="distinct"):
        check_alphas([0.1, 0.1 + 1e-12])  # for_alpha matches to 1e-9: the two bands could not be told apart
    assert check_alphas([0.1, 0.1 + 1e-6]) == (0.1, 0.1 + 1e-6)


def test_splits_file_naming_an_unknown_episode_names_it(features, tmp_path):
    import json
    from types import SimpleNamespace

    from foresight_pl.data.splits import Splits, make_splits
    from foresight_pl.features.shards import read_feature_index

    index = read_feature_index(features[0])
    path = make_splits(SimpleNamespace(episodes=index.episodes, dataset="synthetic"), seed=0).to_path(tmp_path)
    raw = json.loads(path.read_text())
    raw["rounds"][0]["test"].append("ghost_7")  # e.g. a hand-edited file, or one of another data set
    path.write_text(json.dumps(raw))
    with pytest.raises(DataError) as err:
        Splits.from_path(path)
    assert "'ghost_7'" in str(err.value), str(err.value)
    raw["rounds"][0]["test"].remove("ghost_7")
    left_out = raw["rounds"][0]["test"].pop()  # and a round that leaves an episode out names it too
    path.write_text(json.dumps(raw))
    with pytest.raises(DataError, match=repr(left_out)):
        Splits.from_path(path)


def test_scores_file_is_replaced_atomically_and_kept_on_a_bad_record(tmp_path):
    import numpy as np

    from foresight_pl.evaluation.records import EpisodeScores, write_scores

    path = tmp_path / "scores.jsonl"
    write_scores(path, [EpisodeScores("mlp", 0, "ep0", 1, np.array([0.2, 0.8]))], [])  # an earlier run's file
    before = path.read_bytes()
    good = EpisodeScores("mlp", 0, "ep1", 1, np.array([0.1, 0.9]))
    bad = EpisodeScores("mlp", 0, "ep2", 0, np.array([0.1, float("nan")]))
    with pytest.raises(DataError, match="ep2"):
        write_scores(path, [good, bad], [])  # fails after the first record was written
    assert path.read_bytes() == before and not list(tmp_path.glob("*.tmp"))


def test_predictor_with_an_empty_validation_part_fails_when_the_data_module_is_built(tiny_rollouts, tmp_path):
    import json

    from foresight_pl.data.shards import read_index
    from foresight_pl.data.splits import make_splits
    from foresight_pl.predictor.datamodule import RolloutDataModule

    raw = make_splits(read_index(tiny_rollouts)).to_dict()
    r0 = raw["rounds"][0]
    r0["train"], r0["val"] = r0["train"] + r0["val"], []  # every episode still in one part
    (tmp_path / "splits.json").write_text(json.dumps(raw))
    with pytest.raises(ConfigError, match=r"no episodes in the validation part\(s\) \['val'\]"):
        RolloutDataModule(str(tiny_rollouts), split_file=str(tmp_path / "splits.json"), num_workers=0)
