"""The feature-kind table (widths, frame pooling) and combined detector inputs ("hidden+pixels"): parsing and
per-call concatenation, against hand-built arrays."""

from pathlib import Path

import numpy as np
import pytest

from foresight_pl.errors import ConfigError, DataError
from foresight_pl.features.edges import pooled_edges
from foresight_pl.features.kinds import (
    FEATURE_KINDS,
    FRAME_KINDS,
    KINDS,
    ONLINE_KINDS,
    STORAGE_DTYPE,
    concat_kinds,
    frame_kind_arrays,
    kind_parts,
)
from foresight_pl.features.pixels import pooled_pixels
from foresight_pl.features.shards import iter_feature_episodes, write_feature_shards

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


def test_kind_table_widths_and_grids() -> None:
    assert KINDS == ("hidden", "predicted", "policy", "pixels", "edges")
    assert ONLINE_KINDS == ("hidden", "predicted", "pixels", "edges")  # the policy embedding comes from the policy
    assert FRAME_KINDS == ("pixels", "edges")
    assert FEATURE_KINDS["pixels"].width(grid=8) == 192  # 8 x 8 cells x RGB (cpu_small's pixel_size)
    assert FEATURE_KINDS["edges"].width(grid=8) == 384  # 8 x 8 cells x 6 structure-tensor entries
    assert FEATURE_KINDS["hidden"].width(latent_dim=96) == 96
    assert FEATURE_KINDS["policy"].width(policy_dim=7) == 7
    assert FEATURE_KINDS["edges"].grid_for_width(384, "here") == 8
    with pytest.raises(ConfigError, match=r"here 100 values are left, not 3 · grid² for pixels; .* pixel_size"):
        FEATURE_KINDS["pixels"].grid_for_width(100, "here")
    with pytest.raises(ConfigError, match=r"'edges': its width needs edge_grid"):
        FEATURE_KINDS["edges"].width(latent_dim=96)


def test_frame_kinds_of_a_frame_match_the_pooling_functions_and_store_as_float16(tmp_path) -> None:
    frames = np.random.default_rng(0).integers(0, 256, size=(3, 16, 16, 3), dtype=np.uint8)
    arrays = frame_kind_arrays(frames, {"pixels": 4, "edges": 2})
    assert list(arrays) == ["pixels", "edges"]
    np.testing.assert_array_equal(arrays["pixels"], pooled_pixels(frames, 4))
    np.testing.assert_array_equal(arrays["edges"], pooled_edges(frames, 2))
    assert frame_kind_arrays(frames, {"pixels": None, "edges": 2}).keys() == {"edges"}
    assert frame_kind_arrays(frames, {"pixels": 2}, gray=True)["pixels"].shape == (3, 4)  # one luma channel
    record = {"episode_id": "ep0", "label": 0, "hidden": np.ones((3, 2)), **arrays}
    write_feature_shards([record], tmp_path, backbone_info={"name": "test"})
    (ep,) = iter_feature_episodes(tmp_path)
    assert list(ep["features"]) == ["hidden", "pixels", "edges"]  # the table's order
    stored = arrays["edges"].astype(STORAGE_DTYPE).astype(np.float32)
    np.testing.assert_array_equal(ep["features"]["edges"], stored)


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
