"""Combined detector inputs ("hidden+pixels"): parsing and per-call concatenation, against hand-built arrays."""

from pathlib import Path

import numpy as np
import pytest

from foresight_pl.errors import ConfigError, DataError
from foresight_pl.features.kinds import concat_kinds, kind_parts

CPU_SMALL = Path(__file__).resolve().parents[1] / "configs" / "eval" / "cpu_small.yaml"


def test_kind_parts_order_and_errors() -> None:
    assert kind_parts("hidden") == ["hidden"]
    assert kind_parts("pixels+hidden") == ["pixels", "hidden"]
    cases = [("", "expected a feature kind"), ("hidden+", "unknown: \\['']"), ("z+hidden", "unknown: \\['z'\\]"),
             ("hidden+hidden", "each kind may appear once")]  # fmt: skip
    for bad, why in cases:
        with pytest.raises(ConfigError, match=why):
            kind_parts(bad, "methods[0].features")
    with pytest.raises(ConfigError, match=r"methods\[0\]\.features: expected kinds from \['hidden'\]"):
        kind_parts("predicted", "methods[0].features", allowed=("hidden",))


def test_concat_kinds_is_per_call_hstack() -> None:
    h = np.arange(6, dtype=np.float32).reshape(3, 2)
    p = 10 + np.arange(9, dtype=np.float32).reshape(3, 3)
    out = concat_kinds({"hidden": h, "pixels": p, "predicted": h * 0}, ["pixels", "hidden"], "ep0")
    assert out.shape == (3, 5)
    np.testing.assert_array_equal(out[1], [13, 14, 15, 2, 3])
    with pytest.raises(
        DataError, match=r"ep0: the kinds must have one row per call, found lengths \{'hidden': 3, 'pixels': 2\}"
    ):
        concat_kinds({"hidden": h, "pixels": p[:2]}, ["hidden", "pixels"], "ep0")
    with pytest.raises(DataError, match=r"ep0: feature kinds \['pixels'\] are missing"):
        concat_kinds({"hidden": h}, ["hidden", "pixels"], "ep0")


def test_eval_config_accepts_combined_kinds_and_names_a_bad_one() -> None:
    from foresight_pl.evaluation.config import MethodConfig, parse_eval_config

    cfg = parse_eval_config(["--config", str(CPU_SMALL), "--features", "f", "--splits", "s"])
    cfg.methods = [MethodConfig(head="binned_linear", features="hidden+pixels")]
    assert cfg.validate().methods[0].label == "binned_linear/hidden+pixels"
    cfg.methods = [MethodConfig(head="binned_linear", features="hidden+z")]
    with pytest.raises(ConfigError, match=r"method 'binned_linear/hidden\+z' features: .*\(unknown: \['z'\]\)"):
        cfg.validate()
