"""`foresight cache-tokens`: the predictor stage's command."""

from __future__ import annotations

from collections.abc import Sequence

from foresight_pl.errors import ConfigError
from foresight_pl.predictor.tokens import build_backbone_from_config, cache_tokens


def cache_tokens_main(argv: Sequence[str] = ()) -> int:
    """`foresight cache-tokens`: precompute the frozen encoder's tokens of a rollout shard directory."""
    # deferred: jsonargparse only when the verb runs, so its --help stays fast
    from jsonargparse import ArgumentParser

    parser = ArgumentParser(
        prog="foresight cache-tokens",
        description="Encode every frame of rollout shards once with the frozen encoder of a predictor config, so "
        "`foresight fit` trains on the cached tokens (--data.shards OUT) without running the encoder.",
    )
    parser.add_argument("--config", type=str, required=True, help="predictor config (configs/predictor/*.yaml)")
    parser.add_argument("--shards", help="rollout shard directory (default: data.init_args.shards of the config)")
    parser.add_argument("--out", required=True, help="output directory of the token cache")
    parser.add_argument("--batch-frames", type=int, default=64, help="frames encoded at once (default 64)")
    parser.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda (default cpu)")
    parser.add_argument("--overwrite", action="store_true", help="write into a non-empty --out")
    args = parser.parse_args(list(argv))
    from foresight_pl.trainer.config_base import load_config

    config = load_config(args.config)  # with its `base:` file merged under it, as `foresight fit` reads it
    if not isinstance(config, dict):
        raise ConfigError(f"config {args.config}: expected a YAML mapping, found {config!r}")
    shards = args.shards or (config.get("data") or {}).get("init_args", {}).get("shards")
    if not shards:
        raise ConfigError("no rollout shards given: pass --shards or set data.init_args.shards in the config")
    backbone = build_backbone_from_config(config)
    out = cache_tokens(
        backbone,
        shards,
        args.out,
        batch_frames=args.batch_frames,
        device=args.device,
        overwrite=args.overwrite,
        backbone_spec=config["model"]["init_args"]["backbone"],
    )
    print(f"wrote token cache {out} (train with --data.shards {out})")
    return 0
