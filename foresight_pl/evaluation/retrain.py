"""`predictor.mode: per_fold`: in round r, fit the AC predictor on all non-test episodes, then re-extract.

The paper (appendix "Data Splits and Calibration Protocol") lets the AC predictor of round r use every
episode except the test fold r. This module runs the predictor's own `foresight fit` config and the
extraction's own `foresight extract` config in-process, with the round, the data and the output paths
rewritten into copies of those configs (kept as `<output_dir>/predictor/fold<r>/{fit,extract}.yaml`,
so each round's run can be repeated by hand with `foresight fit --config ...`).
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import yaml

from foresight_pl.errors import ConfigError, DataError
from foresight_pl.features.cli import extract_main
from foresight_pl.trainer.cli import run_lightning_cli
from foresight_pl.trainer.config_base import load_config


def _load_yaml(path: str, what: str) -> dict[str, Any]:
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"evaluate config: predictor.{what} {path!r} does not exist")
    data = load_config(p)  # with its `base:` file merged under it, as `foresight fit` reads it
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a YAML mapping, found {type(data).__name__}")
    return data


def _section(cfg: dict[str, Any], key: str, path: str) -> dict[str, Any]:
    value = cfg.get(key)
    if not isinstance(value, dict) or not isinstance(value.get("init_args"), dict):
        raise ConfigError(f"{path}: expected `{key}` with class_path and init_args, found {value!r}")
    return value["init_args"]


def _callbacks(trainer: dict[str, Any]) -> list[dict[str, Any]]:
    cbs = trainer.get("callbacks") or []
    return [cbs] if isinstance(cbs, dict) else list(cbs)


def fit_config_for_round(
    fit_config: str, rollouts: str, splits_file: Path, fold: int, out_dir: Path, max_epochs: int | None
) -> dict[str, Any]:
    """The predictor fit config of round r: data, split, round and every output path rewritten."""
    cfg = _load_yaml(fit_config, "fit_config")
    data = _section(cfg, "data", fit_config)
    data.update({"shards": str(rollouts), "round": int(fold), "split_file": str(splits_file)})
    trainer = cfg.setdefault("trainer", {})
    trainer["default_root_dir"] = str(out_dir)
    if max_epochs is not None:
        trainer["max_epochs"] = int(max_epochs)
    logger = trainer.get("logger")
    if isinstance(logger, dict) and isinstance(logger.get("init_args"), dict) and "save_dir" in logger["init_args"]:
        logger["init_args"]["save_dir"] = str(out_dir)
    for cb in _callbacks(trainer):
        if str(cb.get("class_path", "")).endswith("ModelCheckpoint"):
            cb.setdefault("init_args", {})["dirpath"] = str(out_dir / "checkpoints")
    return cfg


#: Backbone arguments that must agree between the predictor that was fitted and the extraction that uses it.
SHARED_BACKBONE_KEYS = (
    "preset", "predictor_preset", "action_dim", "chunk_len", "action_token", "use_state", "state_dim",
    "context_len", "img_size",
)  # fmt: skip


def extract_config_for_round(
    extract_config: str, rollouts: str, checkpoint: Path, features_dir: Path, fit_cfg: dict[str, Any] | None = None
) -> dict[str, Any]:
    """The extraction config of round r: every episode of `rollouts` with the round's predictor checkpoint.

    The backbone arguments of `fit_cfg` (action width, chunk length, presets, ...) are copied over, so one
    extraction config serves every benchmark whose predictor config it is paired with.
    """
    cfg = _load_yaml(extract_config, "extract_config")
    model = _section(cfg, "model", extract_config)
    model["predictor_checkpoint"] = str(checkpoint)
    fit_backbone = ((fit_cfg or {}).get("model", {}).get("init_args", {}).get("backbone") or {}).get("init_args")
    ext_backbone = (model.get("backbone") or {}).get("init_args")
    if isinstance(fit_backbone, dict) and isinstance(ext_backbone, dict):
        for key in SHARED_BACKBONE_KEYS:
            if key in fit_backbone:
                ext_backbone[key] = fit_backbone[key]
    data = _section(cfg, "data", extract_config)
    data["shards"] = str(rollouts)
    for key in ("splits_file", "round", "parts"):  # every episode: all parts of every round need features
        if key in data:
            data[key] = None
    writers = [cb for cb in _callbacks(cfg.setdefault("trainer", {})) if "out_dir" in cb.get("init_args", {})]
    if len(writers) != 1:
        raise ConfigError(
            f"{extract_config}: expected exactly one trainer callback with init_args.out_dir (the feature writer), "
            f"found {len(writers)}"
        )
    writers[0]["init_args"]["out_dir"] = str(features_dir)
    return cfg


def retrain_and_extract(cfg, fold: int, splits_file: Path, say: Callable[[str], None]) -> Path:
    """Fit round r's AC predictor and extract every episode with it: -> the round's feature directory."""
    base = Path(cfg.output_dir) / "predictor" / f"fold{fold}"
    if base.exists():
        # Extraction skips episodes already in its output: stale features of an earlier predictor must go.
        shutil.rmtree(base)
    base.mkdir(parents=True)
    start = time.perf_counter()
    fit_cfg = fit_config_for_round(
        cfg.predictor.fit_config, cfg.rollouts, splits_file, fold, base, cfg.predictor.max_epochs
    )
    fit_path = base / "fit.yaml"
    fit_path.write_text(yaml.safe_dump(fit_cfg, sort_keys=False))
    say(f"[fold {fold}] fitting the AC predictor on the non-test episodes ({fit_path})")
    cli = run_lightning_cli(["fit", "--config", str(fit_path)])
    ckpt_cb = cli.trainer.checkpoint_callback
    checkpoint = Path(ckpt_cb.best_model_path or ckpt_cb.last_model_path) if ckpt_cb is not None else None
    if checkpoint is None or not checkpoint.is_file():
        raise DataError(f"{fit_path}: the predictor fit of round {fold} wrote no checkpoint (add a ModelCheckpoint)")
    fit_seconds = time.perf_counter() - start

    features_dir = base / "features"
    extract_cfg = extract_config_for_round(
        cfg.predictor.extract_config, cfg.rollouts, checkpoint, features_dir, fit_cfg
    )
    extract_path = base / "extract.yaml"
    extract_path.write_text(yaml.safe_dump(extract_cfg, sort_keys=False))
    say(f"[fold {fold}] extracting z_h, z_p of every episode with {checkpoint.name} -> {features_dir}")
    extract_main(["--config", str(extract_path)])
    say(f"[fold {fold}] predictor {fit_seconds:.1f} s, extraction {time.perf_counter() - start - fit_seconds:.1f} s")
    return features_dir
