"""The `foresight evaluate` configuration: dataclasses parsed from YAML (plus dotted CLI overrides)."""

from __future__ import annotations

import dataclasses
import itertools
import typing
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

from foresight_pl.conformal.alphas import PAPER_ALPHAS, check_alphas
from foresight_pl.conformal.functional import SCHEMES
from foresight_pl.errors import ConfigError
from foresight_pl.evaluation.options import check_config_tree, check_keys, check_typed, parameters
from foresight_pl.features.kinds import kind_parts

HEAD_DEFAULT_KEYS = ("head_kwargs", "detector")  # what `head_defaults[head]` may set for that head's methods


@dataclass
class MethodConfig:
    """One detector to evaluate: a registered head on one feature kind."""

    head: str = "transformer"
    """Detector head name in the `foresight_pl.detectors` registry (mlp, lstm, transformer, or a plugin)."""
    features: str = "predicted"
    """Feature kind the head reads: predicted (z_p), hidden (z_h), policy (policy embedding), pixels (pooled
    frames), edges (pooled colour structure tensor), or several joined by "+" and concatenated per call (e.g.
    hidden+pixels, predicted+edges; docs/evaluation.md)."""
    name: str | None = None
    """Row label in the results table; defaults to `<head>/<features>`."""
    head_kwargs: dict[str, Any] = field(default_factory=dict)
    """Keyword arguments of the head besides input_dim (e.g. hidden_dim, num_layers, dropout): the same
    name and meaning as FailureDetectorModule's `head_kwargs`; merged key by key over `head_defaults[head]`."""
    detector: dict[str, Any] = field(default_factory=dict)
    """This method's overrides of the shared `detector` settings, same keys (e.g. {batch_size: 4096,
    weight_decay: 1.0e-4, module_args: {optimizer: lbfgs}}); merged key by key over `head_defaults[head]`, and
    module_args merged key by key at every level."""

    @property
    def label(self) -> str:
        """The name used in tables, figures and the scores file."""
        return self.name or f"{self.head}/{self.features}"


@dataclass
class BaselineConfig:
    """One baseline detector (foresight_pl.baselines) to evaluate beside the heads, on the same splits."""

    name: str = "safe_mlp"
    """Registered baseline: safe_mlp, safe_lstm, logpzo, safe_logpzo, rnd_otat, rnd, safe_rnd, gauge (and probes)."""
    features: str = "hidden"
    """Feature kind it reads: policy (policy embedding), hidden (z_h), predicted (z_p), pixels (the shards'
    `pixels` kind if any, else frames pooled from the rollouts) or auto (policy where the shards carry it, else
    hidden: the paper's adaptation when no policy embedding exists)."""
    label: str | None = None
    """Row label in the results table; defaults to `<display name> (<features>)`."""
    args: dict[str, Any] = field(default_factory=dict)
    """Keyword arguments of the baseline (its hyper-parameters; see docs/baselines.md)."""
    calibration: str | None = None
    """fcp (functional band, as the heads) or max (constant threshold on running-max scores); None: the method's."""

    @property
    def method_label(self) -> str:
        """The name used in tables, figures and the scores file."""
        if self.label:
            return self.label
        # deferred: torch on first use; importing this module stays light (torch-free)
        from foresight_pl.baselines.methods import display_name

        return f"{display_name(self.name)} ({self.features})"


@dataclass
class DetectorTrainingConfig:
    """How each detector is trained in every fold (FailureDetectorModule + FeatureDataModule)."""

    max_epochs: int = 30
    """Training epochs per fold; the checkpoint with the best val/auroc is kept."""
    patience: int | None = None
    """Stop a fit after this many epochs without a better val/auroc (None: run all max_epochs)."""
    refit_on_val: bool = False
    """After val/auroc has picked the epoch count E, train a fresh head on train + val for E epochs and use it
    (small data: the val rollouts teach too). False: the selected checkpoint itself (paper)."""
    ensemble: int = 1
    """K > 1: a cross-validated ensemble of K heads per fold: the round's train + val rollouts are dealt into K
    label-stratified parts, member j is selected on part j and trained on the rest, the detector's score is
    the members' mean per call, and its bands are fitted on that mean (evaluation/ensemble.py). 1: one head."""
    cross_fit: int = 1
    """K >= 3: cross-fitted calibration: the round's train + val + calib rollouts are dealt into K label-stratified
    parts; member j calibrates on part j, selects on part j + 1 and trains on the rest; the test score is the
    members' mean per call and the bands are fitted on every pool success, each scored by the member that never
    saw it (evaluation/ensemble.py; docs/evaluation.md). 1: off (the split file's own calib part)."""
    train_only_weight: float = 1.0
    """Loss weight of each train-only episode (another task's rollout, `foresight data split --train-only-tasks`)
    relative to 1 for a rollout of the tested tasks; class weights count episodes by these weights. 1: pooled
    as they are; between 0 and 1: the other tasks inform the fit without outvoting the tested task's own
    rollouts (docs/results.md#opt-in-other-tasks-rollouts-as-train-only-data). No effect without train-only episodes."""
    rollout_score: Literal["raw", "calibrated"] = "raw"
    """raw: scores s_t as the head gives them (paper); calibrated: z_t = (s_t − μ_t)/σ_t over the calibration
    successes at call t, bands transformed alike (alarms unchanged, ROC-AUC of max_t z_t); see
    conformal/calibration.py."""
    batch_size: int = 32
    """Episodes per batch (padded to the longest with a mask)."""
    lr: float = 1e-4
    """Adam learning rate (paper: 1e-4)."""
    weight_decay: float = 1e-2
    """L2 regularisation λ (paper: 1e-2)."""
    module_args: dict[str, Any] = field(default_factory=dict)
    """Further FailureDetectorModule keyword arguments (e.g. the early-detection weight)."""
    accelerator: str = "cpu"
    """Lightning accelerator for detector training (cpu, gpu, auto); one device per run, the heads are small."""
    num_workers: int = 0
    """DataLoader workers of the FeatureDataModule (feature episodes are small; 0 avoids process start-up)."""
    num_threads: int | None = None
    """torch intra-op threads while detectors train (None: torch's default). Small heads on a shared CPU run
    far faster with 1: with more threads than free cores, OpenMP workers spin and wait on each other."""
    seed: int = 0
    """Seed of each detector run (the same in every fold, so methods differ only by head and features)."""


@dataclass
class PredictorConfig:
    """Where the world-model features come from."""

    mode: Literal["checkpoint", "per_fold"] = "checkpoint"
    """checkpoint: `features` was extracted once with a given AC predictor; per_fold: in round r the AC
    predictor is fitted on all non-test episodes of r and the features are re-extracted (paper protocol)."""
    fit_config: str | None = None
    """per_fold only: the predictor `foresight fit` config (e.g. configs/predictor/tiny.yaml)."""
    extract_config: str | None = None
    """per_fold only: the `foresight extract` config (e.g. configs/extract/tiny.yaml)."""
    max_epochs: int | None = None
    """per_fold only: override of the predictor's epochs (None keeps the fit config's)."""


@dataclass
class EvalConfig:
    """Everything `foresight evaluate` needs: data, methods, training, α grid and outputs."""

    features: str = ""
    """Feature-shard directory (features.shards format). In per_fold mode: where each round's features go."""
    splits: str | None = None
    """Splits file (data.splits format); defaults to `<rollouts>/splits.json`, then `<features>/splits.json`."""
    output_dir: str = "runs/eval"
    """Where results.md/csv/json, scores.jsonl, figures/ and the per-fold checkpoints are written."""
    rollouts: str | None = None
    """Rollout-shard directory: frames for the qualitative figure and, in per_fold mode, predictor data."""
    methods: list[MethodConfig] = field(default_factory=lambda: [MethodConfig()])
    """Methods (head × feature kind) to run on identical splits."""
    baselines: list[BaselineConfig] = field(default_factory=list)
    """Baseline detectors (SAFE, FAIL-Detect, RND, Gauge-style, probes) run on the same splits and calibration."""
    folds: list[int] = field(default_factory=lambda: [0, 1, 2])
    """Cross-validation rounds to run (round r tests on fold r)."""
    alphas: list[float] = field(default_factory=lambda: list(PAPER_ALPHAS))
    """Significance levels α of the band sweep (default: the paper's grid)."""
    quantile: Literal["finite_sample", "linear"] = "finite_sample"
    """Band quantile: finite_sample (rank ⌈(n+1)(1−α)⌉, carries the guarantee) or linear (reference code)."""
    modulation: Literal["tfunc", "std"] = "tfunc"
    """Band width σ_t: tfunc (the reference) or std (pointwise std over the mean part); docs/conformal.md."""
    split_fraction: float = 0.3
    """Share of the calibration successes that give μ_t, σ_t (the rest give q̂); 0.3 is the reference split."""
    band_scheme: Literal["split", "jackknife"] = "split"
    """split: sets A / B (the paper, finite-sample guarantee); jackknife: leave-one-out, all successes in both."""
    detector: DetectorTrainingConfig = field(default_factory=DetectorTrainingConfig)
    """Detector training settings shared by every method."""
    head_defaults: dict[str, dict[str, Any]] = field(default_factory=dict)
    """Per head name, what every method of that head starts from: {head_kwargs: {...}, detector: {...}} (the
    method's own keys override them key by key; docs/evaluation.md). A later --config replaces the whole table."""
    predictor: PredictorConfig = field(default_factory=PredictorConfig)
    """Source of the features (given checkpoint or per-fold retraining)."""
    figures: bool = True
    """Draw the figures (ROC, balanced accuracy vs α, detection time vs balanced accuracy, score curves)."""
    figure_methods: list[str] | None = None
    """Methods whose score curves over frame strips are drawn (None: the one with the best balanced accuracy)."""
    progress: bool = True
    """Print one progress line per (method, fold)."""
    jobs: int = 1
    """Processes that fit (method, fold) pairs side by side (1: one after another, in this process). Every fit
    seeds itself, so the results do not depend on it; with 1 torch thread per fit (detector.num_threads), 2 on
    a 2-core machine halve the wall time when nothing else runs there."""

    def method_detector(self, method: MethodConfig) -> DetectorTrainingConfig:
        """The detector settings one method trains with: the shared ones, its overrides on top."""
        return method_detector(self.detector, method)

    def validate(self) -> EvalConfig:
        """Apply `head_defaults` to the methods and check every value, typed keys first; raises ConfigError."""
        if not self.features:
            raise ConfigError("evaluate config: `features` (feature-shard directory) is required, found nothing")
        check_head_defaults(self.head_defaults)
        self.methods = [with_head_defaults(m, self.head_defaults) for m in self.methods]
        check_methods(self)
        if not self.methods and not self.baselines:
            raise ConfigError("evaluate config: `methods` or `baselines` must list at least one method, found none")
        self.alphas = list(check_alphas(self.alphas, "evaluate config `alphas`"))
        if not 0.0 < float(self.split_fraction) < 1.0:
            raise ConfigError(
                f"evaluate config: `split_fraction` must lie strictly between 0 and 1, found {self.split_fraction!r}"
            )
        if self.band_scheme not in SCHEMES:
            raise ConfigError(f"evaluate config: `band_scheme` must be split or jackknife, found {self.band_scheme!r}")
        # Deferred: the baseline runner pulls in torch and Lightning; `foresight evaluate --help` parses configs only.
        from foresight_pl.evaluation.baseline_runner import check_baseline_config

        for b in self.baselines:
            check_baseline_config(b, self.features if self.predictor.mode == "checkpoint" else None, self.rollouts)
        labels = [m.label for m in self.methods] + [b.method_label for b in self.baselines]
        if len(set(labels)) != len(labels):
            raise ConfigError(f"evaluate config: method names must be unique, found {labels}")
        for m in self.methods:
            kind_parts(m.features, f"evaluate config: method {m.label!r} features")
        unknown = [m for m in self.figure_methods or [] if m not in labels]
        if unknown:
            raise ConfigError(f"evaluate config: figure_methods {unknown} are not among the methods {labels}")
        if self.jobs < 1:
            raise ConfigError(f"evaluate config: `jobs` must be >= 1, found {self.jobs}")
        if not self.folds or len(set(self.folds)) != len(self.folds) or any(f < 0 for f in self.folds):
            raise ConfigError(f"evaluate config: `folds` must be distinct non-negative rounds, found {self.folds}")
        check_detector(self.detector, "detector")
        for m in self.methods:
            check_detector(self.method_detector(m), f"method {m.label!r}: detector")
        if self.predictor.mode == "per_fold":
            missing = [k for k in ("fit_config", "extract_config") if not getattr(self.predictor, k)]
            if missing or not self.rollouts:
                raise ConfigError(
                    "evaluate config: predictor.mode per_fold needs predictor.fit_config, predictor.extract_config "
                    f"and rollouts; missing {missing + ([] if self.rollouts else ['rollouts'])}"
                )
        return self

    def splits_path(self) -> Path:
        """The splits file to use: the configured one, else splits.json beside the rollouts or features."""
        if self.splits:
            return Path(self.splits)
        for base in (self.rollouts, self.features):
            if base and (Path(base) / "splits.json").is_file():
                return Path(base) / "splits.json"
        raise ConfigError(
            "evaluate config: no splits file given and no splits.json found in "
            f"rollouts={self.rollouts!r} or features={self.features!r}; run `foresight data split` first"
        )


def with_head_defaults(method: MethodConfig, defaults: dict[str, dict[str, Any]]) -> MethodConfig:
    """A method with its head's `head_defaults` under its own head_kwargs / detector keys."""
    base = defaults.get(method.head, {})
    head_kwargs = {**base.get("head_kwargs", {}), **method.head_kwargs}
    return replace(method, head_kwargs=head_kwargs, detector=merge_overrides(base.get("detector", {}), method.detector))


def check_head_defaults(defaults: dict[str, dict[str, Any]]) -> None:
    """Every `head_defaults` name a registered head (did-you-mean), every entry {head_kwargs, detector} mappings."""
    from foresight_pl.registry import DETECTORS

    for head, entry in defaults.items():
        DETECTORS.get(head)  # a misspelt head name would apply to no method: refuse it
        where = f"evaluate config: head_defaults.{head}"
        if not isinstance(entry, dict):
            raise ConfigError(f"{where}: expected a mapping with keys {list(HEAD_DEFAULT_KEYS)}, found {entry!r}")
        check_keys(entry, HEAD_DEFAULT_KEYS, where)
        for key, value in entry.items():
            if not isinstance(value, dict):
                raise ConfigError(f"{where}.{key}: expected a mapping, found {value!r}")


def merge_overrides(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """Detector settings `over` on top of `base`, key by key, module_args merged key by key too."""
    merged = {**base, **over}
    if isinstance(base.get("module_args"), dict) and isinstance(over.get("module_args"), dict):
        merged["module_args"] = {**base["module_args"], **over["module_args"]}
    return merged


def method_detector(shared: DetectorTrainingConfig, method: MethodConfig) -> DetectorTrainingConfig:
    """Shared detector settings with one method's `detector` overrides on top (module_args merged by key)."""
    check_typed(method.detector, _detector_fields(), f"evaluate method {method.label!r}: detector")
    return replace(shared, **merge_overrides(dataclasses.asdict(shared), method.detector))


def _detector_fields() -> dict[str, Any]:
    """Field name -> type hint of DetectorTrainingConfig (what a method's `detector` may override)."""
    return typing.get_type_hints(DetectorTrainingConfig)


def module_parameters() -> dict[str, Any]:
    """FailureDetectorModule's keyword arguments that `module_args` may set, with their type hints."""
    from foresight_pl.detectors.module import FailureDetectorModule

    # head and head_kwargs come from the method, input_dim from the data, lr / weight_decay from `detector`.
    return parameters(FailureDetectorModule, skip=("head", "head_kwargs", "input_dim", "lr", "weight_decay")) or {}


def check_methods(cfg: EvalConfig) -> None:
    """Every method's head registered, head_kwargs its head's parameters, detector / module_args typed keys,
    every baseline's args its class's parameters."""
    from foresight_pl.registry import DETECTORS

    module_params = module_parameters()
    check_typed(cfg.detector.module_args, module_params, "evaluate config: detector.module_args")
    for m in cfg.methods:
        where = f"evaluate method {m.label!r}"
        check_typed(m.head_kwargs, parameters(DETECTORS.get(m.head), skip=("input_dim",)), f"{where}: head_kwargs")
        det = method_detector(cfg.detector, m)
        check_typed(det.module_args, module_params, f"{where}: detector.module_args")
    from foresight_pl.baselines.methods import BASELINES, check_baseline_name

    for b in cfg.baselines:
        check_baseline_name(b.name)
        params = parameters(BASELINES[b.name][0], skip=("input_dim", "seed"))
        if params is not None:
            params["pixels_grid"] = int  # read by the runner (frames pooled from the rollouts), not the class
        check_typed(b.args, params, f"evaluate baseline {b.method_label!r}: args")


def check_detector(det: DetectorTrainingConfig, where: str) -> None:
    """Check detector settings the types alone do not; `where` names them in the message (ConfigError)."""
    if det.num_threads is not None and det.num_threads < 1:
        raise ConfigError(f"evaluate config: {where}.num_threads must be >= 1, found {det.num_threads}")
    if det.patience is not None and det.patience < 1:
        raise ConfigError(f"evaluate config: {where}.patience must be >= 1 or null, found {det.patience}")
    if det.ensemble < 1:
        raise ConfigError(f"evaluate config: {where}.ensemble must be >= 1, found {det.ensemble}")
    if det.ensemble > 1 and det.refit_on_val:
        raise ConfigError(
            f"evaluate config: {where}.ensemble > 1 and {where}.refit_on_val both set; the ensemble already "
            "trains on the val rollouts (each member on the parts it does not validate on): choose one"
        )
    if det.cross_fit < 1 or det.cross_fit == 2:
        raise ConfigError(
            f"evaluate config: {where}.cross_fit must be 1 (off) or >= 3 (one calib, one val and at least one "
            f"train part per member), found {det.cross_fit}"
        )
    if det.cross_fit > 1 and det.ensemble > 1:
        raise ConfigError(
            f"evaluate config: {where}.cross_fit > 1 and {where}.ensemble > 1 both set; cross-fitting is already an "
            "ensemble of its K members: choose one"
        )
    if not 0.0 < det.train_only_weight <= 1.0:
        raise ConfigError(
            f"evaluate config: {where}.train_only_weight must be in (0, 1] (0 would be leaving the train-only "
            f"episodes out of the split), found {det.train_only_weight}"
        )
    if det.max_epochs < 1:
        raise ConfigError(f"evaluate config: {where}.max_epochs must be >= 1, found {det.max_epochs}")
    if det.batch_size < 1:
        raise ConfigError(f"evaluate config: {where}.batch_size must be >= 1, found {det.batch_size}")


def build_parser():
    """The jsonargparse parser of `foresight evaluate` (config file + dotted overrides)."""
    # deferred: jsonargparse on first use; importing this module stays light (torch-free)
    from jsonargparse import ActionConfigFile, ArgumentParser

    parser = ArgumentParser(
        prog="foresight evaluate",
        description="Run the paper's 3-fold evaluation protocol and write the results table, figures and scores.",
        exit_on_error=False,
    )
    parser.add_argument("--config", action=ActionConfigFile, help="YAML file with the keys below")
    parser.add_class_arguments(EvalConfig, nested_key=None, fail_untyped=False)
    return parser


def parse_eval_config(argv: list[str]) -> EvalConfig:
    """Parse `--config file.yaml` plus overrides into a validated EvalConfig; bad input raises ConfigError."""
    # deferred: jsonargparse on first use; importing this module stays light (torch-free)
    from jsonargparse import ArgumentError

    for path in _config_files(argv):
        check_config_tree(_read_yaml(path), EvalConfig, f"evaluate config {path}")
    parser = build_parser()
    try:
        ns = parser.parse_args(argv)
        init = parser.instantiate_classes(ns)
    except (ArgumentError, ValueError, TypeError) as err:
        message = " ".join(line.strip() for line in str(err).splitlines() if line.strip())  # the CLI prints one line
        raise ConfigError(f"foresight evaluate: invalid configuration: {message}") from err
    values = {k: v for k, v in vars(init).items() if k != "config" and k != "__path__"}
    return EvalConfig(**values).validate()


def load_eval_config(path: str | Path, **overrides: Any) -> EvalConfig:
    """Load a YAML eval config file, with keyword overrides of top-level keys: -> EvalConfig."""
    argv = ["--config", str(path)]
    for key, value in overrides.items():
        argv += [f"--{key}", str(value)]
    return parse_eval_config(argv)


def _config_files(argv: list[str]) -> list[str]:
    """The `--config` arguments of argv that are files (jsonargparse also takes YAML text there)."""
    paths = [v for k, v in itertools.pairwise(argv) if k == "--config"]
    paths += [a.split("=", 1)[1] for a in argv if a.startswith("--config=")]
    return [p for p in paths if "\n" not in p and Path(p).is_file()]


def _read_yaml(path: str) -> Any:
    """A config file's raw YAML (its keys are checked before jsonargparse, which names no close match)."""
    import yaml

    try:
        return yaml.safe_load(Path(path).read_text())
    except yaml.YAMLError as err:
        raise ConfigError(f"evaluate config {path}: not valid YAML ({' '.join(str(err).split())})") from None
