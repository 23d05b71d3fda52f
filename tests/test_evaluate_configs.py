"""Every shipped eval config parses and validates; per-fold retraining rewrites the right config keys."""

from __future__ import annotations

from pathlib import Path

import pytest

from foresight_pl.conformal.alphas import PAPER_ALPHAS
from foresight_pl.errors import ConfigError
from foresight_pl.evaluation.config import parse_eval_config
from foresight_pl.evaluation.retrain import extract_config_for_round, fit_config_for_round

ROOT = Path(__file__).resolve().parents[1]
EVAL_CONFIGS = sorted((ROOT / "configs" / "eval").glob("*.yaml"))
PAPER_STYLE = [p for p in EVAL_CONFIGS if p.stem != "lewm_cpu"]  # lewm_cpu: LeWM's rows, tested below


def test_there_is_an_eval_config_per_benchmark():
    names = {p.stem for p in EVAL_CONFIGS}
    assert {"tiny", "libero_long", "maniskill_long", "behavior1k", "real_franka", "real_reactorx"} <= names


def test_lewm_eval_config_reads_lewm_latents_beside_the_frame_and_surprise():
    cfg = parse_eval_config(["--config", str(ROOT / "configs" / "eval" / "lewm_cpu.yaml")])
    assert tuple(cfg.alphas) == PAPER_ALPHAS
    kinds = {"predicted", "hidden", "pixels", "predicted+pixels"}
    assert {(m.head, m.features) for m in cfg.methods} == {("binned_linear", k) for k in kinds}
    assert all(cfg.method_detector(m).cross_fit == 5 for m in cfg.methods)  # as cpu_small's binned_linear rows
    assert {b.name for b in cfg.baselines} == {"surprise", "logpzo"}  # surprise beside FAIL-Detect
    assert (cfg.modulation, cfg.band_scheme, cfg.detector.rollout_score) == ("std", "jackknife", "calibrated")


@pytest.mark.parametrize("path", PAPER_STYLE, ids=lambda p: p.stem)
def test_shipped_eval_configs_parse(path):
    cfg = parse_eval_config(["--config", str(path)])
    assert tuple(cfg.alphas) == PAPER_ALPHAS
    # The paper's three heads on both latents everywhere; cpu_small adds the small-data binned_linear head.
    heads = ("mlp", "lstm", "transformer") + (("binned_linear",) if path.stem == "cpu_small" else ())
    pairs = {(h, k) for h in heads for k in ("predicted", "hidden")}
    # cpu_small also reads the pooled frame, alone and beside z, and the colour edges, alone and beside the
    # pooled frame (its extraction config writes the pixels and edges kinds)
    pixel_kinds = ("pixels", "predicted+pixels", "hidden+pixels", "edges", "pixels+edges")
    extra = {("binned_linear", k) for k in pixel_kinds} if path.stem == "cpu_small" else set()
    assert {(m.head, m.features) for m in cfg.methods} == pairs | extra
    if path.stem == "cpu_small":
        assert cfg.detector.rollout_score == "calibrated" and cfg.detector.module_args["standardize"]
        # Small data: the band's σ_t is the pointwise std, every calibration success used leave-one-out
        # (docs/results.md#the-band).
        assert (cfg.modulation, cfg.split_fraction, cfg.band_scheme) == ("std", 0.5, "jackknife")
        # binned_linear alone is fitted by full-batch L-BFGS and refitted on train + val; the paper's heads keep Adam.
        for m in cfg.methods:
            det = cfg.method_detector(m)
            lbfgs = det.module_args.get("optimizer", "adam") == "lbfgs"
            assert lbfgs == det.refit_on_val == (m.head == "binned_linear") and det.module_args["standardize"]
            assert not lbfgs or (det.batch_size >= 4096 and det.weight_decay == 1e-4)
            # ... and scored by the causal average of its per-call probability (a = 0.3); the paper's heads raw.
            assert det.module_args.get("score_smoothing") == (0.3 if lbfgs else None)
            # ... and cross-fitted in 5 parts (every non-test rollout calibrates once, round 8); Adam heads: off.
            assert det.cross_fit == (5 if lbfgs else 1) and det.ensemble == 1
    else:
        assert all(cfg.method_detector(m).cross_fit == 1 for m in cfg.methods)  # the paper's protocol
        # The paper's benchmarks keep the reference band (FAIL-Detect / SAFE: Tfunc, 30 % for μ_t, σ_t, split).
        assert (cfg.modulation, cfg.split_fraction, cfg.band_scheme) == ("tfunc", 0.3, "split")
    if cfg.predictor.mode == "per_fold":
        assert (ROOT / cfg.predictor.fit_config).is_file() and (ROOT / cfg.predictor.extract_config).is_file()
        assert cfg.detector.max_epochs == 300 and cfg.detector.batch_size == 512 and cfg.detector.lr == 1e-4


def _cpu_small_and_overlay(name: str):
    """(cpu_small, cpu_small + configs/eval/overlays/<name>.yaml), both parsed by the evaluate parser."""
    small = ["--config", str(ROOT / "configs/eval/cpu_small.yaml")]
    overlay = ["--config", str(ROOT / f"configs/eval/overlays/{name}.yaml")]
    return parse_eval_config(small), parse_eval_config([*small, *overlay])


def test_few_hundred_rollouts_overlay_changes_only_what_it_says():
    base, cfg = _cpu_small_and_overlay("few_hundred_rollouts")
    assert [m.label for m in cfg.methods] == [m.label for m in base.methods]
    for m in cfg.methods:
        det = cfg.method_detector(m)
        assert det.refit_on_val and det.module_args["standardize"]  # every head refitted, inputs standardised
        assert det.module_args.get("score_smoothing") is None  # the raw per-call score at this size
        if m.head == "binned_linear":  # 16 bins on z, 8 beside the 768 pooled-pixel inputs
            frame = {"pixels", "edges"} & set(m.features.split("+"))
            assert m.head_kwargs == {"num_bins": 8 if frame else 16}
            assert det.module_args["optimizer"] == "lbfgs"
    # the rest of cpu_small is untouched
    # the band: cpu_small's std / 0.5, with the split again (the jackknife helps only with ~10 successes)
    assert (base.band_scheme, cfg.band_scheme) == ("jackknife", "split")
    # with ~50 calibration successes per round the band is not the limit: no cross-fitting (its 5x cost)
    assert all(cfg.method_detector(m).cross_fit == 1 for m in cfg.methods)
    assert (cfg.modulation, cfg.split_fraction, cfg.detector.rollout_score) == ("std", 0.5, "calibrated")
    assert cfg.detector.max_epochs == base.detector.max_epochs and cfg.detector.lr == base.detector.lr


def test_the_callback_grid_is_the_same_list():
    from foresight_pl.conformal.callback import PAPER_ALPHAS as CALLBACK_ALPHAS

    assert tuple(CALLBACK_ALPHAS) == PAPER_ALPHAS


def test_per_fold_mode_needs_its_configs():
    with pytest.raises(ConfigError, match=r"missing \['fit_config', 'extract_config', 'rollouts'\]"):
        parse_eval_config(["--features", "x", "--predictor.mode", "per_fold"])


def test_round_configs_point_every_output_into_the_round_folder(tmp_path):
    fit = fit_config_for_round(
        str(ROOT / "configs/predictor/maniskill_long.yaml"), "data/ms/rollouts", tmp_path / "s.json", 2, tmp_path, 7
    )
    data = fit["data"]["init_args"]
    assert (data["shards"], data["round"], data["split_file"]) == ("data/ms/rollouts", 2, str(tmp_path / "s.json"))
    assert "test" not in data["train_parts"] + data["val_parts"]
    assert fit["trainer"]["max_epochs"] == 7 and fit["trainer"]["default_root_dir"] == str(tmp_path)
    ckpts = [c for c in fit["trainer"]["callbacks"] if c["class_path"].endswith("ModelCheckpoint")]
    assert ckpts and all(c["init_args"]["dirpath"] == str(tmp_path / "checkpoints") for c in ckpts)

    ext = extract_config_for_round(
        str(ROOT / "configs/extract/vjepa2_vitg.yaml"), "data/ms/rollouts", tmp_path / "p.ckpt", tmp_path / "f", fit
    )
    assert ext["model"]["init_args"]["predictor_checkpoint"] == str(tmp_path / "p.ckpt")
    # The extraction config is LIBERO's (7-D, chunks of 10); ManiSkill's predictor is 8-D with chunks of 16.
    backbone = ext["model"]["init_args"]["backbone"]["init_args"]
    assert (backbone["action_dim"], backbone["chunk_len"]) == (8, 16)
    assert ext["data"]["init_args"]["shards"] == "data/ms/rollouts" and ext["data"]["init_args"]["round"] is None
    writer = [c for c in ext["trainer"]["callbacks"] if "out_dir" in c["init_args"]]
    assert writer[0]["init_args"]["out_dir"] == str(tmp_path / "f")


def test_missing_round_config_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match=r"predictor\.fit_config 'nope\.yaml' does not exist"):
        fit_config_for_round("nope.yaml", "r", tmp_path / "s.json", 0, tmp_path, None)


def test_figure_methods_must_be_configured_methods():
    with pytest.raises(ConfigError, match=r"figure_methods \['lstm/hidden'\] are not among the methods"):
        parse_eval_config(["--features", "x", "--figure_methods", "[lstm/hidden]"])


def test_cpu_small_extraction_writes_the_kinds_its_eval_config_reads():
    import yaml

    cfg = parse_eval_config(["--config", str(ROOT / "configs/eval/cpu_small.yaml")])
    needed = {k for m in cfg.methods for k in m.features.split("+")}
    extract = yaml.safe_load((ROOT / "configs/extract/cpu_small.yaml").read_text())["model"]["init_args"]
    written = {"hidden", "predicted"} | ({"pixels"} if extract.get("pixel_size") else set())
    written |= {"edges"} if extract.get("edge_grid") else set()
    assert needed <= written and {"pixels", "edges"} <= needed


def test_demo_methods_read_only_what_the_demo_extraction_writes():
    import yaml

    cfg = parse_eval_config(
        ["--config", str(ROOT / "configs/eval/cpu_small.yaml"), "--config", str(ROOT / "configs/demo/eval.yaml")]
    )
    needed = {k for m in cfg.methods for k in m.features.split("+")}
    demo = yaml.safe_load((ROOT / "configs/demo/extract.yaml").read_text())["model"]["init_args"]
    frame_kinds = {"pixels": "pixel_size", "edges": "edge_grid"}
    written = {"predicted", "hidden"} | {k for k, opt in frame_kinds.items() if demo[opt]}
    assert needed == written == {"predicted", "hidden", "pixels", "edges"}


def test_detection_quality_benchmark_runs_each_kind_with_the_configs_own_settings_for_it():
    import importlib.util

    spec = importlib.util.spec_from_file_location("detection_quality", ROOT / "benchmarks/detection_quality.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    cfg = parse_eval_config(
        ["--config", str(ROOT / "configs/eval/cpu_small.yaml"),
         "--config", str(ROOT / "configs/eval/overlays/few_hundred_rollouts.yaml")]
    )  # fmt: skip
    template = bench.method_template
    bins = {k: template(cfg, "binned_linear", k).head_kwargs["num_bins"] for k in ("hidden", "hidden+pixels")}
    assert bins == {"hidden": 16, "hidden+pixels": 8}  # the overlay's own row for each kind
    assert bench.method_template(cfg, "binned_linear", "pixels").head_kwargs == {"num_bins": 8}
    unlisted = bench.method_template(cfg, "binned_linear", "predicted+hidden")
    assert unlisted.features == "predicted" and unlisted.head_kwargs == {"num_bins": 16}  # the head's first row
    assert bench.method_template(cfg, "my_head", "hidden").head == "my_head"  # a head the config lacks: plain
    # the probes learn from what the heads learn from: calib too once a head is cross-fitted (cpu_small)
    small = parse_eval_config(["--config", str(ROOT / "configs/eval/cpu_small.yaml")])
    # by default the reference kinds, then every other kind the config reads (cpu_small: its frame kinds too)
    assert bench.default_kinds(small) == [
        "predicted", "hidden", "pixels", "predicted+pixels", "hidden+pixels", "edges", "pixels+edges",
    ]  # fmt: skip
    tiny = parse_eval_config([a for c in bench.DEFAULT_CONFIGS for a in ("--config", c)])
    assert bench.default_kinds(tiny) == ["predicted", "hidden", "pixels", "pixels+edges"]  # the demo overlay's row
    assert bench.default_probe_parts(small, ["binned_linear"], ["pixels"]) == "train,val,calib"
    assert bench.default_probe_parts(small, ["mlp", "transformer"], ["hidden"]) == "train,val"
    assert bench.default_probe_parts(cfg, ["binned_linear"], ["hidden"]) == "train,val"  # the overlay: no cross-fit


def test_success_deviation_overlay_changes_only_the_binned_linear_read_out():
    base, cfg = _cpu_small_and_overlay("success_deviation")
    assert [m.label for m in cfg.methods] == [m.label for m in base.methods]
    for m, b in zip(cfg.methods, base.methods):
        det, bdet = cfg.method_detector(m), base.method_detector(b)
        if m.head == "binned_linear":
            assert m.head_kwargs == {**b.head_kwargs, "success_deviation": True}
            assert det.weight_decay == 1e-3 and bdet.weight_decay == 1e-4
            assert {**vars(det), "weight_decay": 0} == {**vars(bdet), "weight_decay": 0}  # cross_fit, refit, lbfgs kept
        else:
            assert m == b and det == bdet
