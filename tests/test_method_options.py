"""Typed eval-method options: unknown or mistyped keys refused by name before any fit; head_defaults; head_kwargs."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import yaml

from foresight_pl.data.splits import make_splits
from foresight_pl.errors import ConfigError, PluginError
from foresight_pl.evaluation.config import parse_eval_config
from foresight_pl.features.shards import write_feature_shards

ROOT = Path(__file__).resolve().parents[1]
FORESIGHT = Path(sys.executable).with_name("foresight")


@pytest.fixture(scope="module")
def features(tmp_path_factory) -> tuple[Path, Path]:
    """Twelve real feature episodes and their 3-fold split file."""
    root = tmp_path_factory.mktemp("optfeat")
    rng = np.random.default_rng(0)
    records = (
        {"episode_id": f"ep{i:02d}", "label": i % 2, "task": "t", "policy": "p", "exec_horizon": 4,
         "failure_onset": 1 if i % 2 else None, "predicted": rng.normal(size=(6, 4)).astype(np.float32),
         "hidden": rng.normal(size=(6, 4)).astype(np.float32)}
        for i in range(12)
    )  # fmt: skip
    index = write_feature_shards(records, root / "features", backbone_info={"name": "toy"})
    splits = make_splits(SimpleNamespace(episodes=index.episodes, dataset="toy"), n_folds=3, seed=0)
    return root / "features", splits.to_path(root / "splits.json")


def _write(tmp_path: Path, features: tuple[Path, Path], **extra) -> Path:
    cfg = {"features": str(features[0]), "splits": str(features[1]), "output_dir": str(tmp_path / "eval"),
           "figures": False, "detector": {"max_epochs": 1, "num_threads": 1}, **extra}  # fmt: skip
    path = tmp_path / "eval.yaml"
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    return path


def test_module_args_typo_exits_2_naming_the_key_before_any_fit(tmp_path, features):
    # The first method is fine; the typo is in the second, so a check made lazily per method would fit one first.
    methods = [{"head": "mlp", "features": "predicted"},
               {"head": "mlp", "features": "hidden", "detector": {"module_args": {"score_smoothng": 0.3}}}]  # fmt: skip
    config = _write(tmp_path, features, methods=methods)
    result = subprocess.run([str(FORESIGHT), "evaluate", "--config", str(config)], capture_output=True, text=True,
                            timeout=300)  # fmt: skip
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert result.returncode == 2 and len(lines) == 1 and "Traceback" not in result.stderr, result.stderr[-2000:]
    assert "'mlp/hidden'" in lines[0] and "module_args: unknown key 'score_smoothng'" in lines[0]
    assert "Did you mean 'score_smoothing'?" in lines[0]
    assert not (tmp_path / "eval").exists() and result.stdout == ""  # nothing trained, nothing written


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        (
            {"detector": {"module_args": {"optimizer": "sgd"}}},
            "detector.module_args.optimizer: expected 'adam' | 'lbfgs'",
        ),
        ({"detector": {"module_args": {"standardize": 3}}}, "module_args.standardize: expected bool, found 3"),
        (
            {"methods": [{"head": "mlp", "head_kwargs": {"hidden_dm": 8}}]},
            "unknown key 'hidden_dm'. Did you mean 'hidden_dim'?",
        ),
        (
            {"methods": [{"head": "mlp", "head_kwargs": {"hidden_dim": 8.5}}]},
            "head_kwargs.hidden_dim: expected int, found 8.5",
        ),
        (
            {"methods": [{"head": "mlp", "detector": {"pateince": 3}}]},
            "detector: unknown key 'pateince'. Did you mean 'patience'?",
        ),
        (
            {"methods": [{"head": "mlp", "detector": {"patience": [3]}}]},
            "detector.patience: expected int | None, found [3]",
        ),
        (
            {"methods": [{"head": "mlp", "featurs": "hidden"}]},
            "methods[0]: unknown key 'featurs'. Did you mean 'features'?",
        ),
        ({"detecter": {"lr": 0.1}}, "unknown key 'detecter'. Did you mean 'detector'?"),
        ({"detector": {"module_args": {"lr": 0.1}}}, "module_args: unknown key 'lr'"),  # lr is detector.lr
        (
            {"baselines": [{"name": "safe_mlp", "args": {"hiden_dim": 8}}]},
            "args: unknown key 'hiden_dim'. Did you mean",
        ),
        ({"baselines": [{"name": "safe_mlp", "args": {"epochs": 1.5}}]}, "args.epochs: expected int, found 1.5"),
    ],
    ids=[
        "literal",
        "bool",
        "head-key",
        "head-type",
        "override-key",
        "override-type",
        "method-key",
        "top-key",
        "lr",
        "baseline-key",
        "baseline-type",
    ],
)
def test_mistyped_keys_are_refused_by_name(tmp_path, features, extra, needle):
    with pytest.raises(ConfigError) as err:
        parse_eval_config(["--config", str(_write(tmp_path, features, **extra))])
    assert needle in str(err.value) and "\n" not in str(err.value), str(err.value)


def test_head_args_is_refused_with_the_name_to_use(tmp_path, features):
    config = _write(tmp_path, features, methods=[{"head": "mlp", "head_args": {"hidden_dim": 8}}])
    with pytest.raises(ConfigError, match="unknown key 'head_args': the head's arguments are called 'head_kwargs'"):
        parse_eval_config(["--config", str(config)])
    config = _write(tmp_path, features, head_defaults={"mlp": {"head_args": {"hidden_dim": 8}}})
    with pytest.raises(ConfigError, match=r"head_defaults\.mlp: unknown key 'head_args'.*'head_kwargs'"):
        parse_eval_config(["--config", str(config)])
    # ... and the shipped configs, code and docs use the one name
    for path in [*ROOT.glob("configs/**/*.yaml"), *ROOT.glob("docs/*.md"), ROOT / "README.md"]:
        if path.name != "quality.md":  # the round notes quote the settings of their time
            assert "head_args" not in path.read_text().replace("(`head_args`, an", ""), path


def test_head_defaults_apply_under_each_methods_own_keys(tmp_path, features):
    defaults = {
        "mlp": {
            "head_kwargs": {"hidden_dim": 8, "num_layers": 3},
            "detector": {"patience": 2, "module_args": {"optimizer": "lbfgs", "standardize": True}},
        }
    }
    methods = [{"head": "mlp", "features": "predicted"},
               {"head": "mlp", "features": "hidden", "head_kwargs": {"hidden_dim": 4},
                "detector": {"patience": 5, "module_args": {"standardize": False}}},
               {"head": "lstm", "features": "hidden"}]  # fmt: skip
    shared = {"max_epochs": 1, "num_threads": 1, "module_args": {"max_loss_weight": 0.5}}
    cfg = parse_eval_config(["--config", str(_write(tmp_path, features, head_defaults=defaults, methods=methods,
                                                    detector=shared))])  # fmt: skip
    plain, own, other = cfg.methods
    assert plain.head_kwargs == {"hidden_dim": 8, "num_layers": 3} and own.head_kwargs == {
        "hidden_dim": 4,
        "num_layers": 3,
    }
    assert other.head_kwargs == {} and cfg.method_detector(other).patience is None
    det = cfg.method_detector(own)
    assert det.patience == 5 and det.max_epochs == 1
    assert det.module_args == {"max_loss_weight": 0.5, "optimizer": "lbfgs", "standardize": False}
    assert cfg.method_detector(plain).module_args == {"max_loss_weight": 0.5, "optimizer": "lbfgs", "standardize": True}
    # a misspelt head name would apply to no method: refused with the registry's "did you mean"
    config = _write(tmp_path, features, head_defaults={"mpl": {"head_kwargs": {}}}, methods=methods)
    with pytest.raises(PluginError, match="Did you mean 'mlp'"):
        parse_eval_config(["--config", str(config)])
    config = _write(tmp_path, features, head_defaults={"mlp": {"detectr": {}}}, methods=methods)
    with pytest.raises(ConfigError, match=r"head_defaults\.mlp: unknown key 'detectr'\. Did you mean 'detector'\?"):
        parse_eval_config(["--config", str(config)])


def _resolved(*names: str) -> dict[str, tuple]:
    """label -> (head_kwargs, the method's full detector settings) of the shipped configs `names`, in order."""
    argv = [a for n in names for a in ("--config", str(ROOT / "configs/eval" / n))]
    cfg = parse_eval_config(argv)
    return {m.label: (m.head_kwargs, cfg.method_detector(m)) for m in cfg.methods}


LABELS = ["mlp/predicted", "lstm/predicted", "transformer/predicted", "mlp/hidden", "lstm/hidden", "transformer/hidden"]
PIXEL_KINDS = ["predicted", "hidden", "pixels", "predicted+pixels", "hidden+pixels", "edges", "pixels+edges"]
SHARED_MODULE_ARGS = {"standardize": True, "max_loss_weight": 0.0}


def test_cpu_small_and_its_overlays_resolve_to_the_values_they_had_written_out():
    """The values the configs had when every method spelt its block out (dumped before head_defaults)."""
    small = _resolved("cpu_small.yaml")
    assert list(small) == LABELS + [f"binned_linear/{k}" for k in PIXEL_KINDS]
    assert small["transformer/hidden"][0] == {"hidden_dim": 64, "ff_dim": 256}
    assert small["mlp/hidden"][1].module_args == SHARED_MODULE_ARGS and small["mlp/hidden"][1].patience == 15
    kw, det = small["binned_linear/pixels+edges"]
    assert kw == {"num_bins": 8}
    assert (det.batch_size, det.weight_decay, det.patience, det.refit_on_val, det.cross_fit, det.lr) == (
        4096, 1e-4, 8, True, 5, 1e-3)  # fmt: skip
    assert det.module_args == {**SHARED_MODULE_ARGS, "optimizer": "lbfgs", "score_smoothing": 0.3}
    few = _resolved("cpu_small.yaml", "overlays/few_hundred_rollouts.yaml")
    assert list(few) == list(small)
    assert [few[f"binned_linear/{k}"][0]["num_bins"] for k in PIXEL_KINDS] == [16, 16, 8, 8, 8, 8, 8]
    kw, det = few["binned_linear/hidden"]
    assert det.cross_fit == 1 and det.refit_on_val and det.module_args == {**SHARED_MODULE_ARGS, "optimizer": "lbfgs"}
    assert few["lstm/hidden"][1].refit_on_val and few["lstm/hidden"][0] == {"hidden_dim": 64}
    dev = _resolved("cpu_small.yaml", "overlays/success_deviation.yaml")
    assert list(dev) == list(small)
    kw, det = dev["binned_linear/edges"]
    assert kw == {"num_bins": 8, "success_deviation": True} and det.weight_decay == 1e-3 and det.cross_fit == 5
    assert dev["mlp/predicted"] == small["mlp/predicted"]
