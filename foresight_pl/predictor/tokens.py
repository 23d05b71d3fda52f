"""The token cache: precompute the frozen encoder's targets of a rollout shard directory once.

Also the digest of what training changes (`trainable_digest`, over foresight_pl.io.digest), which ties a
cache, a predictor-only checkpoint and a configured encoder together, and building a predictor config's
backbone without a Trainer.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from foresight_pl.backbones.base import Backbone
from foresight_pl.data.io import write_json_atomic
from foresight_pl.data.shards import decode_call, iter_raw_samples, read_index
from foresight_pl.errors import ConfigError
from foresight_pl.io.digest import state_dict_digest, tensors_digest
from foresight_pl.registry import resolve_class_paths


def trainable_digest(backbone: Backbone) -> str:
    """Digest of what training changes: the `predictor` module's state if there is one, else the declared
    trainable parameters (`parameter_groups`)."""
    predictor = getattr(backbone, "predictor", None)
    if predictor is not None:
        return state_dict_digest(predictor)
    return tensors_digest({n: p for g in backbone.parameter_groups() for n, p in g["params"]})


TOKENS_FORMAT = "foresight-tokens"


def build_backbone_from_config(config: dict[str, Any]) -> Backbone:
    """Instantiate model.init_args.backbone of a predictor config (class_path/init_args), after its seed."""
    # deferred: jsonargparse on first use; importing this module stays light
    from jsonargparse import ArgumentParser
    from lightning.pytorch import seed_everything

    try:
        spec = config["model"]["init_args"]["backbone"]
    except (KeyError, TypeError):
        raise ConfigError("the config has no model.init_args.backbone (is it a configs/predictor/ file?)") from None

    spec = resolve_class_paths(spec, "backbone")  # `class_path: cosmos_ac` -> the plugin's dotted class path
    parser = ArgumentParser(exit_on_error=False)
    parser.add_argument("--backbone", type=Backbone)
    namespace = parser.parse_object({"backbone": spec})
    seed = config.get("seed_everything")
    if seed is not None and not isinstance(seed, bool):  # (0 == False, so test the type, not the value)
        # The same seed as `foresight fit` right before instantiation (parsing itself draws random numbers),
        # so a randomly initialised (tiny) encoder is the same one; the cache's digest check confirms it.
        seed_everything(int(seed), verbose=False)
    return parser.instantiate_classes(namespace).backbone


def cache_tokens(
    backbone: Backbone,
    shards: str | Path,
    out_dir: str | Path,
    *,
    batch_frames: int = 64,
    device: str = "cpu",
    overwrite: bool = False,
    backbone_spec: Any = None,
) -> Path:
    """Encode every frame of a rollout shard directory once and write a token cache with the same layout.

    Each call sample keeps its key and gets ``tokens.npy`` (float16 (N, D), the layer-normed encoder
    tokens = the training targets), ``chunk.npy``, ``state.npy`` (if any) and ``meta.json``. The cache has
    the source's index.json (same shards and episodes), its splits.json, and ``tokens.json`` recording the
    encoder's digest so a model with another encoder refuses to train on it.
    """
    # deferred: webdataset on first use; importing this module stays light
    import webdataset as wds

    from foresight_pl.predictor.datamodule import TOKENS_FILE

    src, out = Path(shards), Path(out_dir)
    index = read_index(src)
    if out.resolve() == src.resolve():
        raise ConfigError(f"the token cache must go to another directory than the rollout shards ({src})")
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise ConfigError(f"{out} is not empty; choose an empty directory or pass --overwrite")
    out.mkdir(parents=True, exist_ok=True)
    backbone = backbone.to(device).eval()

    def flush(pending: list[dict[str, Any]], writer: Any) -> None:
        frames = torch.from_numpy(np.stack([c["frame"] for c in pending]))[:, None]  # (n, 1, H, W, 3)
        with torch.no_grad():
            tokens = backbone.encode(backbone.preprocess(frames.to(device)))[:, 0]  # (n, N, D)
        for call, tok in zip(pending, tokens.float().cpu().numpy().astype(np.float16)):
            sample = {
                "__key__": call["key"],
                "tokens.npy": tok,
                "chunk.npy": call["chunk"],
                "meta.json": {
                    "episode_id": call["episode_id"],
                    "t": call["t"],
                    "num_calls": call["num_calls"],
                    "label": call["label"],
                },
            }
            if call["state"] is not None:
                sample["state.npy"] = call["state"]
            writer.write(sample)
        pending.clear()

    for shard in index.shards:
        path = out / shard.name
        with wds.TarWriter(str(path)) as writer:
            pending: list[dict[str, Any]] = []
            for raw in iter_raw_samples(src / shard.name):
                pending.append(decode_call(raw, index))
                if len(pending) >= batch_frames:
                    flush(pending, writer)
            if pending:
                flush(pending, writer)
        shard.num_bytes = path.stat().st_size
    index.to_path(out)
    if (src / "splits.json").is_file():
        (out / "splits.json").write_bytes((src / "splits.json").read_bytes())
    first = backbone.encode(backbone.preprocess(torch.zeros(1, 1, *index.image_size, 3, dtype=torch.uint8).to(device)))
    info = {
        "format": TOKENS_FORMAT,
        "version": 1,
        "source": str(src.resolve()),
        "backbone": backbone_spec if backbone_spec is not None else type(backbone).__qualname__,
        "encoder_digest": state_dict_digest(backbone.encoder),
        "tokens_per_frame": int(first.shape[2]),
        "feature_dim": int(first.shape[3]),
        "dtype": "float16",
    }
    write_json_atomic(out / TOKENS_FILE, info)
    return out
