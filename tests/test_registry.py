"""Entry-point registry: discovery, lazy loading, type checks and "did you mean" errors on a fake distribution."""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest

from foresight_pl.errors import PluginError
from foresight_pl.registry import BACKBONE_GROUP, BACKBONES, DETECTOR_GROUP, DETECTORS, Registry


def _fake_distribution(root: Path, name: str, entry_points: str, module_source: str) -> None:
    """Write `<name>.py` and a `<name>-0.1.dist-info` that importlib.metadata discovers on sys.path."""
    (root / f"{name}.py").write_text(textwrap.dedent(module_source))
    info = root / f"{name}-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(textwrap.dedent(entry_points))


@pytest.fixture
def fake_plugin(tmp_path, monkeypatch):
    _fake_distribution(
        tmp_path,
        "fake_foresight_plugin",
        f"""
        [{BACKBONE_GROUP}]
        fake-world-model = fake_foresight_plugin:FakeBackbone
        not-a-backbone = fake_foresight_plugin:NotABackbone
        broken = fake_foresight_plugin_missing:Thing
        """,
        """
        from foresight_pl.backbones.base import Backbone

        class FakeBackbone(Backbone):
            feature_dim, action_dim, context_len = 3, 2, 1
            def encode(self, frames): return frames
            def predict(self, tokens, chunks, states=None): return tokens
            def features(self, frames, chunks, states=None): return {}

        class NotABackbone:
            pass
        """,
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    return Registry(BACKBONE_GROUP, "backbone", "foresight_pl.backbones.base:Backbone")


def test_fake_distribution_is_discovered_and_loads(fake_plugin):
    assert "fake-world-model" in fake_plugin.names()
    cls = fake_plugin.get("fake-world-model")
    assert cls.__name__ == "FakeBackbone"
    assert fake_plugin.create("fake-world-model").feature_dim == 3
    info = {row.name: row for row in fake_plugin.infos()}["fake-world-model"]
    assert (info.distribution, info.version, info.value) == (
        "fake_foresight_plugin",
        "0.1",
        "fake_foresight_plugin:FakeBackbone",
    )


def test_wrong_type_is_rejected_with_origin(fake_plugin):
    with pytest.raises(PluginError, match=r"not-a-backbone.*fake_foresight_plugin.*subclass of .*Backbone"):
        fake_plugin.get("not-a-backbone")


def test_import_failure_names_distribution(fake_plugin):
    with pytest.raises(PluginError, match=r"'broken' from 'fake_foresight_plugin'.*failed to import"):
        fake_plugin.get("broken")


def test_unknown_name_suggests_close_names_and_lists_all(fake_plugin):
    with pytest.raises(PluginError) as info:
        fake_plugin.get("fake-world-modle")
    message = str(info.value)
    assert "Did you mean 'fake-world-model'" in message
    assert "vjepa2 (foresight-pl)" in message
    assert BACKBONE_GROUP in message
    assert not message.startswith("'")  # KeyError would quote the whole text


def test_builtins_are_registered_through_entry_points():
    assert "vjepa2" in BACKBONES.names()
    assert {"mlp", "lstm", "transformer"} <= set(DETECTORS.names())
    # (CI also installs plugin distributions, so only the built-ins' origin is checked.)
    builtins = {"mlp", "lstm", "transformer", "vjepa2"}
    rows = [r for r in DETECTORS.infos() + BACKBONES.infos() if r.name in builtins]
    assert len(rows) == 4 and all(row.distribution == "foresight-pl" for row in rows)
    assert {r.group for r in rows} == {DETECTOR_GROUP, BACKBONE_GROUP}


def test_class_path_names_resolve_through_the_registry_with_did_you_mean():
    from foresight_pl.errors import ConfigError
    from foresight_pl.registry import resolve_class_path, resolve_class_paths

    assert resolve_class_path("vjepa2") == "foresight_pl.backbones.vjepa2.backbone.VJEPA2Backbone"
    assert resolve_class_path("CSVLogger") == "CSVLogger"  # jsonargparse's own short class names pass
    with pytest.raises(PluginError, match=r"'vjepa'.*Did you mean 'vjepa2'\?"):
        resolve_class_path("vjepa")
    with pytest.raises(
        ConfigError, match=r"has no class 'VJEPA2Backbon'.*Did you mean.*vjepa2\.backbone\.VJEPA2Backbone'"
    ):
        resolve_class_path("foresight_pl.backbones.vjepa2.backbone.VJEPA2Backbon")
    with pytest.raises(ConfigError, match=r"cannot import module 'foresight_pl\.backbones\.vjepa\.backbone'"):
        resolve_class_path("foresight_pl.backbones.vjepa.backbone.VJEPA2Backbone")
    cfg = {
        "model": {"init_args": {"backbone": {"class_path": "vjepa2", "init_args": {"preset": "tiny"}}}},
        "trainer": {"callbacks": [{"class_path": "lightning.pytorch.callbacks.ModelCheckpoint"}]},
    }
    out = resolve_class_paths(cfg)
    assert out["model"]["init_args"]["backbone"] == {
        "class_path": "foresight_pl.backbones.vjepa2.backbone.VJEPA2Backbone",
        "init_args": {"preset": "tiny"},
    }
    assert out["trainer"] == cfg["trainer"] and cfg["model"]["init_args"]["backbone"]["class_path"] == "vjepa2"


def test_cli_args_resolve_names_in_config_files_and_overrides(tmp_path):
    import yaml

    from foresight_pl.registry import resolve_cli_args

    plain = tmp_path / "plain.yaml"
    plain.write_text(yaml.safe_dump({"model": {"class_path": "foresight_pl.backbones.base.Backbone"}}))
    named = tmp_path / "named.yaml"
    named.write_text(yaml.safe_dump({"model": {"init_args": {"backbone": {"class_path": "vjepa2"}}}}))
    args = resolve_cli_args(
        [
            "fit",
            "--config",
            str(plain),
            "--config",
            str(named),
            "--model.init_args.backbone=vjepa2",
            "--trainer.max_epochs",
            "2",
        ]
    )
    assert args[:3] == ["fit", "--config", str(plain)]  # unchanged file: passed as a path
    assert yaml.safe_load(args[4])["model"]["init_args"]["backbone"]["class_path"].endswith("VJEPA2Backbone")
    assert args[5:] == [
        "--model.init_args.backbone=foresight_pl.backbones.vjepa2.backbone.VJEPA2Backbone",
        "--trainer.max_epochs",
        "2",
    ]


def test_plugins_marks_broken_duplicate_and_wrong_type_entries_and_exits_2(tmp_path):
    """Real entry points: two fake distributions on PYTHONPATH, seen by the console script's importlib.metadata."""
    import os
    import subprocess
    import sys

    _fake_distribution(
        tmp_path,
        "fake_plugin_a",
        f"""
        [{BACKBONE_GROUP}]
        fake-ok = fake_plugin_a:FakeBackbone
        fake-dup = fake_plugin_a:FakeBackbone
        fake-broken = fake_plugin_missing:Thing
        [{DETECTOR_GROUP}]
        fake-wrong = fake_plugin_a:NotAHead
        """,
        """
        from foresight_pl.backbones.base import Backbone

        class FakeBackbone(Backbone):
            feature_dim, action_dim, context_len = 3, 2, 1
            def encode(self, frames): return frames
            def predict(self, tokens, chunks, states=None): return tokens

        class NotAHead:
            pass
        """,
    )
    _fake_distribution(
        tmp_path, "fake_plugin_b", f"[{BACKBONE_GROUP}]\nfake-dup = fake_plugin_b:Other\n", "Other = 1\n"
    )
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")])}
    exe = Path(sys.executable).with_name("foresight")
    result = subprocess.run([str(exe), "plugins"], capture_output=True, text=True, timeout=300, env=env)
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr[-2000:]
    rows = {line.split()[0]: line.split()[1] for line in result.stdout.splitlines() if line.startswith("  ")}
    assert rows["fake-ok"] == "ok" and rows["vjepa2"] == "ok" and rows["mlp"] == "ok"
    assert (rows["fake-broken"], rows["fake-wrong"], rows["fake-dup"]) == ("BROKEN", "WRONG", "DUPLICATE")
    dup_rows = [line for line in result.stdout.splitlines() if line.split()[:1] == ["fake-dup"]]
    assert len(dup_rows) == 2  # both registrations listed, both marked
    error = [line for line in result.stderr.splitlines() if line.startswith("foresight: error:")]
    assert len(error) == 1 and "3 plugin problem(s)" in error[0]
    assert (
        "fake-broken (broken)" in error[0]
        and "fake-wrong (wrong type)" in error[0]
        and "fake-dup (duplicate)" in error[0]
    )
    assert "fake_plugin_a (fake_plugin_a:FakeBackbone), fake_plugin_b (fake_plugin_b:Other)" in result.stderr


def test_backbone_did_you_mean_offers_backbones_only():
    from foresight_pl.registry import resolve_class_paths, resolve_cli_args

    # 'lstn' is one letter from the head 'lstm' and far from every backbone: no head may be suggested
    for attempt in (
        lambda: resolve_cli_args(["--model.init_args.backbone", "lstn"]),
        lambda: resolve_cli_args(["--model.init_args.backbone.class_path=lstn"]),
        lambda: resolve_class_paths({"model": {"init_args": {"backbone": {"class_path": "lstn"}}}}),
    ):
        with pytest.raises(PluginError) as err:
            attempt()
        assert "lstm" not in str(err.value) and "mlp" not in str(err.value) and "vjepa2" in str(err.value)
        assert "'foresight_pl.backbones'" in str(err.value) and "foresight_pl.detectors" not in str(err.value)
    with pytest.raises(PluginError, match=r"Did you mean 'vjepa2'\?"):
        resolve_cli_args(["--model.init_args.backbone", "vjepa"])


def test_null_backbone_on_the_command_line_is_none_not_a_plugin_name():
    """`--model.init_args.backbone null` (jsonargparse's None) through the console script: the extract config's
    backbone becomes None (rebuilt from the checkpoint), as configs/extract/cpu_small.yaml writes it."""
    import subprocess
    import sys

    import yaml

    from foresight_pl.registry import resolve_cli_args

    args = ["--model.init_args.backbone=null", "--x.backbone", "None", "--y.backbone.class_path", "~"]
    assert resolve_cli_args(args) == args
    exe = Path(sys.executable).with_name("foresight")
    config = Path(__file__).resolve().parents[1] / "configs/extract/tiny.yaml"
    cmd = [str(exe), "extract", "--config", str(config), "--model.init_args.backbone", "null", "--print_config"]
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    assert yaml.safe_load(result.stdout)["model"]["init_args"]["backbone"] is None
