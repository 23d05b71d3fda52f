"""Every YAML under configs/ parses through its verb's real parser (`--print_config`) and keeps its values."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from foresight_pl.cli import main
from foresight_pl.trainer.config_base import load_config

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
# folder -> the verb that reads its files; demo/ files are overlays on the tiny config of their stage.
VERBS = {"predictor": "fit", "detector": "fit", "extract": "extract", "eval": "evaluate"}
DEMO_BASE = {"predictor": ("fit", "predictor/tiny.yaml"), "extract": ("extract", "extract/tiny.yaml"),
             "eval": ("evaluate", "eval/tiny.yaml"), "lewm_eval": ("evaluate", "eval/lewm_cpu.yaml")}  # fmt: skip


def _argv(path: Path) -> list[str]:
    rel = path.relative_to(CONFIGS)
    if rel.parts[0] == "demo":
        verb, base = DEMO_BASE[path.stem]
        return [verb, "--config", str(CONFIGS / base), "--config", str(path)]
    return [VERBS[rel.parts[0]], "--config", str(path)]


def _same(src, out, where: str) -> None:
    """Every value written in the file is in the resolved config at the same place (defaults may be added)."""
    if isinstance(src, dict):
        if isinstance(out, list) and len(out) == 1 and "class_path" in src:
            out = out[0]  # LightningCLI resolves one callback given as a dict into a one-item list
        assert isinstance(out, dict), f"{where}: {out!r} is not a mapping"
        for key, value in src.items():
            assert key in out, f"{where}.{key} missing from the resolved config"
            _same(value, out[key], f"{where}.{key}")
    elif isinstance(src, list):
        assert isinstance(out, list) and len(out) == len(src), f"{where}: {out!r} vs {src!r}"
        for i, (a, b) in enumerate(zip(src, out)):
            _same(a, b, f"{where}[{i}]")
    elif isinstance(src, float):
        assert out == pytest.approx(src), where
    else:
        assert out == src, f"{where}: file says {src!r}, resolved {out!r}"


ALL = sorted(CONFIGS.rglob("*.yaml"))


def test_every_config_folder_has_a_verb():
    assert {p.relative_to(CONFIGS).parts[0] for p in ALL} == set(VERBS) | {"demo"}
    assert {p.stem for p in (CONFIGS / "demo").glob("*.yaml")} <= set(DEMO_BASE)


@pytest.mark.parametrize("path", ALL, ids=lambda p: str(p.relative_to(CONFIGS)))
def test_config_parses_with_print_config(path, capsys):
    try:
        code = main([*_argv(path), "--print_config"])
    except SystemExit as exit_:
        code = exit_.code
    out, err = capsys.readouterr()
    assert code in (0, None), err[-2000:]
    resolved = yaml.safe_load(out)
    _same(load_config(path), resolved, path.name)  # a `base:` file's keys under the file's own
