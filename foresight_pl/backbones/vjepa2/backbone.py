"""VJEPA2Backbone: the frozen V-JEPA 2 encoder + the V-JEPA 2-AC predictor behind the Backbone interface.

Token space: :meth:`VJEPA2Backbone.encode` returns every frame encoded alone (duplicated 2-frame tubelet)
and then normalised with the non-affine layer norm, exactly the targets of AC training (spec §5.2);
:meth:`VJEPA2Backbone.predict` returns the predictor output after the same layer norm, so both live in one
space and `hidden` and `predicted` features are comparable.
"""

from __future__ import annotations

from contextlib import nullcontext
from dataclasses import asdict, dataclass, replace
from typing import Literal

import torch

from foresight_pl.backbones.base import Backbone
from foresight_pl.backbones.checkpoints import load_into, read_checkpoint
from foresight_pl.backbones.vjepa2 import presets
from foresight_pl.backbones.vjepa2.ac_predictor import ACPredictor, copy_last_init_
from foresight_pl.backbones.vjepa2.checkpoint import load_encoder_checkpoint, load_predictor_checkpoint
from foresight_pl.backbones.vjepa2.encoder import VJEPA2Encoder
from foresight_pl.backbones.vjepa2.losses import ac_training_losses, normalize_tokens
from foresight_pl.backbones.vjepa2.preprocess import FramePreprocessor, preprocess_frames
from foresight_pl.errors import ConfigError, DataError


@dataclass(frozen=True)
class VJEPA2Config:
    """Every option of :class:`VJEPA2Backbone` once, typed; :meth:`resolved` checks them and fills defaults."""

    preset: str = "tiny"
    predictor_preset: str = "tiny"
    action_dim: int = 4
    chunk_len: int = 8
    action_token: str = "flatten"
    exec_horizon: int | None = None
    use_state: bool = False
    state_dim: int | None = None
    use_extrinsics: bool = False
    extrinsics_dim: int = 6
    context_len: int = 8
    img_size: int | None = None
    crop_ratio: float = 1.0
    checkpoint: str | None = None
    checkpoint_key: str = "encoder"
    predictor_checkpoint: str | None = None
    predictor_checkpoint_key: str = "predictor"
    predictor_depth: int | None = None
    predictor_width: int | None = None
    predictor_heads: int | None = None
    predictor_init: str = "random"
    activation_checkpointing: bool = False
    encode_batch_frames: int | None = None
    pool_grid: int = 1

    def resolved(self) -> VJEPA2Config:
        """A copy with exec_horizon and img_size filled in, after checking every option (ConfigError)."""
        enc_cfg = presets.encoder_preset(self.preset)
        presets.predictor_preset(self.predictor_preset)  # an unknown preset fails here, before any weights
        if self.action_token not in ("flatten", "sum"):
            raise ConfigError(f"action_token must be 'flatten' or 'sum', found {self.action_token!r}")
        if self.action_dim < 1 or self.chunk_len < 1 or self.context_len < 1:
            raise ConfigError(
                f"action_dim, chunk_len and context_len must be >= 1, found {self.action_dim}, {self.chunk_len}, "
                f"{self.context_len}"
            )
        exec_horizon = self.chunk_len if self.exec_horizon is None else self.exec_horizon
        if not 1 <= exec_horizon <= self.chunk_len:
            raise ConfigError(f"exec_horizon must be in [1, chunk_len={self.chunk_len}], found {exec_horizon}")
        if self.predictor_init not in ("random", "copy_last"):
            raise ConfigError(f"predictor_init must be 'random' or 'copy_last', found {self.predictor_init!r}")
        if self.predictor_init == "copy_last" and self.predictor_checkpoint:
            raise ConfigError(
                "predictor_init='copy_last' initialises a predictor trained from scratch; it cannot be "
                f"combined with predictor_checkpoint={self.predictor_checkpoint!r}"
            )
        if self.use_state and (self.state_dim is None or self.state_dim < 1):
            raise ConfigError(f"use_state=True needs a positive state_dim, found {self.state_dim}")
        size = enc_cfg.img_size if self.img_size is None else self.img_size
        if size % enc_cfg.patch_size:
            raise ConfigError(f"img_size {size} is not a multiple of the patch size {enc_cfg.patch_size}")
        grid_side = size // enc_cfg.patch_size
        if self.pool_grid < 1 or grid_side % self.pool_grid:
            raise ConfigError(
                f"pool_grid must be a positive divisor of the {grid_side}x{grid_side} patch grid "
                f"(img_size {size} / patch {enc_cfg.patch_size}), found {self.pool_grid}"
            )
        if not 0 < self.crop_ratio <= 1:
            raise ConfigError(f"crop_ratio must be in (0, 1], found {self.crop_ratio}")
        return replace(self, exec_horizon=exec_horizon, img_size=size)


class VJEPA2Backbone(Backbone):
    """V-JEPA 2 encoder (frozen) + AC predictor; see docs/backbones.md for every option.

    Args (keyword only):
        preset: encoder preset (vit_large, vit_huge, vit_giant, vit_giant_384, vit_base, tiny, tiny_ref).
        predictor_preset: AC predictor preset (ac_vitg, vit_base, small, tiny, tiny_ref).
        action_dim: width A of one action of a chunk.
        chunk_len: actions Hc per chunk (the policy's prediction horizon).
        action_token: "flatten" (Linear over Hc*A, default from scratch) or "sum" (sum of the first
            exec_horizon actions, a Linear over A: the official 7-D delta action for the released predictor).
        exec_horizon: actions of a chunk actually executed (H'); only used by "sum"; default chunk_len.
        use_state: add a state token per step (the official predictor has one).
        state_dim: width S of the state (required with use_state).
        use_extrinsics: add a camera extrinsics token per step (width extrinsics_dim, official 6).
        extrinsics_dim: width of the extrinsics vector.
        context_len: window K of policy calls `features` accepts (the predictor itself takes any length).
        img_size: square frame size the encoder sees (default: the preset's, 256 / 384 / 64).
        crop_ratio: preprocessing resizes the short side to img_size / crop_ratio, then centre-crops;
            1.0 keeps the full short side (default), 224/256 is the hub's eval transform.
        checkpoint: official encoder file (vitl.pt, vith.pt, vitg.pt, vitg-384.pt, vjepa2-ac-vitg.pt).
        checkpoint_key: "encoder" (what the hub loads) or "target_encoder" (EMA weights).
        predictor_checkpoint: AC predictor weights (vjepa2-ac-vitg.pt or a Lightning checkpoint).
        predictor_checkpoint_key: top-level key holding them ("predictor"; "state_dict" for Lightning).
        predictor_depth / predictor_width / predictor_heads: override the predictor preset.
        predictor_init: "random" is the official from-scratch init (the paper's); "copy_last" starts the
            predictor as the copy-last-frame predictor (`copy_last_init_`, needs predictor width >= encoder
            width), for small predictors trained briefly (docs/predictor.md, "Starting from copy-last").
        activation_checkpointing: recompute predictor blocks in backward (saves memory when training).
        encode_batch_frames: encode at most this many frames at once (bounds memory for large models).
        pool_grid: pooled features (z_h, z_p) are the mean over all patches (1, the paper's) or the means of a
            pool_grid x pool_grid grid of patch cells, concatenated (width pool_grid² · D): a global mean
            keeps what is in the image but not where, which small scenes need (docs/results.md#predictor-and-latents).
    """

    def __init__(
        self,
        *,
        preset: str = "tiny",
        predictor_preset: str = "tiny",
        action_dim: int | Literal["auto"] = 4,
        chunk_len: int | Literal["auto"] = 8,
        action_token: Literal["flatten", "sum"] = "flatten",
        exec_horizon: int | Literal["auto"] | None = None,
        use_state: bool = False,
        state_dim: int | Literal["auto"] | None = None,
        use_extrinsics: bool = False,
        extrinsics_dim: int = 6,
        context_len: int = 8,
        img_size: int | Literal["auto"] | None = None,
        crop_ratio: float = 1.0,
        checkpoint: str | None = None,
        checkpoint_key: str = "encoder",
        predictor_checkpoint: str | None = None,
        predictor_checkpoint_key: str = "predictor",
        predictor_depth: int | None = None,
        predictor_width: int | None = None,
        predictor_heads: int | None = None,
        predictor_init: Literal["random", "copy_last"] = "random",
        activation_checkpointing: bool = False,
        encode_batch_frames: int | None = None,
        pool_grid: int = 1,
    ) -> None:
        super().__init__()
        dims = {
            "action_dim": action_dim,
            "chunk_len": chunk_len,
            "exec_horizon": exec_horizon,
            "state_dim": state_dim,
            "img_size": img_size,
        }
        auto = [k for k, v in dims.items() if v == "auto"]
        if auto:
            raise ConfigError(
                f"{', '.join(auto)}: 'auto' is read from the shards' index.json by `foresight fit|extract` "
                "(data.init_args.shards) before the backbone is built; in Python pass numbers, or "
                "foresight_pl.data.auto_dims.resolve_auto(init_args, ShardIndex.from_path(shards), where)"
            )
        cfg = VJEPA2Config(
            preset=preset, predictor_preset=predictor_preset, action_dim=action_dim, chunk_len=chunk_len,
            action_token=action_token, exec_horizon=exec_horizon, use_state=use_state, state_dim=state_dim,
            use_extrinsics=use_extrinsics, extrinsics_dim=extrinsics_dim, context_len=context_len,
            img_size=img_size, crop_ratio=crop_ratio, checkpoint=checkpoint, checkpoint_key=checkpoint_key,
            predictor_checkpoint=predictor_checkpoint, predictor_checkpoint_key=predictor_checkpoint_key,
            predictor_depth=predictor_depth, predictor_width=predictor_width, predictor_heads=predictor_heads,
            predictor_init=predictor_init, activation_checkpointing=activation_checkpointing,
            encode_batch_frames=encode_batch_frames, pool_grid=pool_grid,
        ).resolved()  # fmt: skip
        enc_cfg = presets.encoder_preset(cfg.preset)
        # Plain constructor arguments, for feature-shard metadata and reproducible configs (see describe()).
        self.init_args = asdict(cfg)
        self.config = cfg
        self._set_attributes(cfg, enc_cfg)
        # Encoder first, then predictor: the order random initialisation draws in (same seed, same weights).
        self.encoder = self._build_encoder(cfg, enc_cfg)
        self.predictor = self._build_predictor(cfg, enc_cfg)

    def _set_attributes(self, cfg: VJEPA2Config, enc_cfg: presets.EncoderConfig) -> None:
        for name in ("preset", "predictor_preset", "action_dim", "chunk_len", "action_token", "exec_horizon",
                     "use_state", "use_extrinsics", "context_len", "img_size", "crop_ratio", "encode_batch_frames",
                     "checkpoint", "predictor_checkpoint", "pool_grid"):  # fmt: skip
            setattr(self, name, getattr(cfg, name))
        size = cfg.img_size
        self.state_dim = cfg.state_dim if cfg.use_state else None
        self.image_size = (size, size)
        self.grid = (size // enc_cfg.patch_size, size // enc_cfg.patch_size)
        self.tokens_per_frame = self.grid[0] * self.grid[1]
        self.feature_dim = enc_cfg.embed_dim

    @staticmethod
    def _build_encoder(cfg: VJEPA2Config, enc_cfg: presets.EncoderConfig) -> VJEPA2Encoder:
        # With a checkpoint the modules are built on the meta device and adopt the memory-mapped tensors,
        # so a 4 GB file never needs 8 GB of RAM.
        with torch.device("meta") if cfg.checkpoint else nullcontext():
            encoder = VJEPA2Encoder.from_config(enc_cfg, img_size=cfg.img_size)
        if cfg.checkpoint:
            load_encoder_checkpoint(encoder, cfg.checkpoint, key=cfg.checkpoint_key)
        encoder.requires_grad_(False)
        encoder.eval()
        return encoder

    def _build_predictor(self, cfg: VJEPA2Config, enc_cfg: presets.EncoderConfig) -> ACPredictor:
        pred_cfg = presets.predictor_preset(cfg.predictor_preset)
        action_in = cfg.action_dim * cfg.chunk_len if cfg.action_token == "flatten" else cfg.action_dim
        pred_kwargs = dict(
            embed_dim=enc_cfg.embed_dim,
            action_dim=action_in,
            state_dim=cfg.state_dim if cfg.use_state else None,
            extrinsics_dim=cfg.extrinsics_dim if cfg.use_extrinsics else None,
            use_extrinsics=cfg.use_extrinsics,
            grid_size=self.grid,
            activation_checkpointing=cfg.activation_checkpointing,
        )
        for name, value in (
            ("depth", cfg.predictor_depth),
            ("predictor_embed_dim", cfg.predictor_width),
            ("num_heads", cfg.predictor_heads),
        ):
            if value is not None:
                pred_kwargs[name] = value
        width = pred_kwargs.get("predictor_embed_dim", pred_cfg.embed_dim)
        heads = pred_kwargs.get("num_heads", pred_cfg.num_heads)
        if width % heads or width // heads < 6 or (width // heads) % 2:
            raise ConfigError(
                f"predictor width {width} with {heads} heads gives head dim {width / heads:g}; 3D RoPE needs an "
                "even head dim of at least 6 that divides the width"
            )
        with torch.device("meta") if cfg.predictor_checkpoint else nullcontext():
            predictor = ACPredictor.from_config(pred_cfg, **pred_kwargs)
        if cfg.predictor_checkpoint:
            load_predictor_checkpoint(predictor, cfg.predictor_checkpoint, key=cfg.predictor_checkpoint_key)
        if cfg.predictor_init == "copy_last":
            if width < enc_cfg.embed_dim:
                raise ConfigError(
                    f"predictor_init='copy_last' needs a predictor at least as wide as the encoder, found width "
                    f"{width} < encoder width {enc_cfg.embed_dim}; set predictor_width >= {enc_cfg.embed_dim}"
                )
            copy_last_init_(predictor)
        return predictor

    @classmethod
    def tiny_for_tests(cls) -> VJEPA2Backbone:
        """Tiny encoder + predictor at 64x64 (16 tokens per frame), state token on, 4-step window."""
        return cls(
            preset="tiny",
            predictor_preset="tiny",
            action_dim=4,
            chunk_len=3,
            use_state=True,
            state_dim=5,
            context_len=4,
        )

    def describe(self) -> dict:
        """JSON-ready description: {"backbone": "vjepa2", "class_path", "init_args"} (no file hashing)."""
        return {
            "backbone": "vjepa2",
            "class_path": f"{type(self).__module__}.{type(self).__qualname__}",
            "init_args": dict(self.init_args),
        }

    # -- module state ---------------------------------------------------------------------------------
    def train(self, mode: bool = True) -> VJEPA2Backbone:
        """Set train/eval mode; the frozen encoder stays in eval mode always."""
        super().train(mode)
        self.encoder.eval()
        return self

    @property
    def device(self) -> torch.device:
        """Device of the model's parameters."""
        return next(self.predictor.parameters()).device

    @property
    def dtype(self) -> torch.dtype:
        """Floating dtype of the model's parameters."""
        return next(self.predictor.parameters()).dtype

    # -- inputs ---------------------------------------------------------------------------------------
    def preprocess(self, frames: torch.Tensor) -> torch.Tensor:
        """uint8 (..., H, W, 3) -> ImageNet-normalised (..., 3, img_size, img_size) on the model's device."""
        return preprocess_frames(frames, self.img_size, self.crop_ratio, device=self.device, dtype=self.dtype)

    def _as_input(self, frames: torch.Tensor, ndim: int) -> torch.Tensor:
        # uint8 HWC frames are preprocessed here; float frames must already be (..., 3, img, img).
        if frames.dtype == torch.uint8:
            frames = self.preprocess(frames)
        expected = (3, self.img_size, self.img_size)
        if frames.ndim != ndim or tuple(frames.shape[-3:]) != expected:
            lead = "(B, K, " if ndim == 5 else "(B, "
            raise DataError(
                f"expected preprocessed frames {lead}3, {self.img_size}, {self.img_size}) or uint8 frames "
                f"{lead}H, W, 3), found shape {tuple(frames.shape)} dtype {frames.dtype}"
            )
        return self._cast(frames)

    def _cast(self, x: torch.Tensor) -> torch.Tensor:
        # Match the weights' dtype (e.g. after .double()); under autocast the autocast dtype rules instead.
        if x.dtype == self.dtype or torch.is_autocast_enabled(x.device.type):
            return x
        return x.to(self.dtype)

    def action_vectors(self, chunks: torch.Tensor) -> torch.Tensor:
        """One action token input per step: chunks (B, K, Hc, A) -> (B, K, Hc*A) ("flatten") or (B, K, A) ("sum")."""
        if chunks.ndim != 4 or tuple(chunks.shape[-2:]) != (self.chunk_len, self.action_dim):
            raise DataError(
                f"expected action chunks (B, K, chunk_len={self.chunk_len}, action_dim={self.action_dim}), "
                f"found shape {tuple(chunks.shape)}"
            )
        chunks = chunks.to(self.dtype)
        if self.action_token == "flatten":
            return chunks.flatten(-2)
        # Sum of the executed per-step deltas = the displacement over the call (the official 7-D action).
        return chunks[:, :, : self.exec_horizon].sum(dim=2)

    def _check_states(self, states: torch.Tensor | None, batch: int, steps: int) -> torch.Tensor | None:
        if not self.use_state:
            return None
        if states is None or states.ndim != 3 or tuple(states.shape) != (batch, steps, self.state_dim):
            found = None if states is None else tuple(states.shape)
            raise DataError(f"expected states (B={batch}, K={steps}, state_dim={self.state_dim}), found {found}")
        return states.to(self.dtype)

    # -- encoder --------------------------------------------------------------------------------------
    @torch.no_grad()
    def encode_raw(self, frames: torch.Tensor) -> torch.Tensor:
        """Encoder output before the feature layer norm, each frame alone: (B, K, 3, h, w) -> (B, K, N, D)."""
        frames = self._as_input(frames, 5)
        b, k = frames.shape[:2]
        flat = frames.flatten(0, 1)
        step = self.encode_batch_frames or flat.shape[0]
        out = torch.cat([self.encoder.forward_frames(flat[i : i + step]) for i in range(0, flat.shape[0], step)])
        return out.view(b, k, self.tokens_per_frame, self.feature_dim)

    def encode(self, frames: torch.Tensor) -> torch.Tensor:
        """Frozen encoding + non-affine LN, per frame: (B, K, 3, h, w) or uint8 (B, K, H, W, 3) -> (B, K, N, D)."""
        with torch.no_grad():
            return normalize_tokens(self.encode_raw(frames))

    def encode_frame(self, frame: torch.Tensor) -> torch.Tensor:
        """Encode one new frame per batch item, for a ring buffer: (B, 3, h, w) or uint8 (B, H, W, 3) -> (B, N, D)."""
        frame = self._as_input(frame, 4)
        return self.encode(frame[:, None])[:, 0]

    # -- predictor ------------------------------------------------------------------------------------
    def _step(
        self,
        tokens: torch.Tensor,
        actions: torch.Tensor,
        states: torch.Tensor | None,
        extrinsics: torch.Tensor | None,
    ) -> torch.Tensor:
        # One predictor call in token space: layer-normed tokens in, layer-normed predictions out.
        out = self.predictor(tokens, actions, states, extrinsics, grid=self.grid)
        return normalize_tokens(out)

    def _check_tokens(self, tokens: torch.Tensor) -> None:
        expected = (self.tokens_per_frame, self.feature_dim)
        if tokens.ndim != 4 or tuple(tokens.shape[-2:]) != expected:
            raise DataError(
                f"expected tokens (B, K, N={self.tokens_per_frame}, D={self.feature_dim}), found {tuple(tokens.shape)}"
            )

    def _check_extrinsics(self, extrinsics: torch.Tensor | None, batch: int, steps: int) -> torch.Tensor | None:
        if not self.use_extrinsics:
            return None
        e_dim = self.predictor.extrinsics_dim
        if extrinsics is None or tuple(extrinsics.shape) != (batch, steps, e_dim):
            found = None if extrinsics is None else tuple(extrinsics.shape)
            raise DataError(f"expected extrinsics (B={batch}, K={steps}, {e_dim}), found {found}")
        return extrinsics.to(self.dtype)

    def predict(
        self,
        tokens: torch.Tensor,
        chunks: torch.Tensor,
        states: torch.Tensor | None = None,
        extrinsics: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Layer-normed prediction after each chunk: (B, K, N, D), (B, K, Hc, A), (B, K, S) -> (B, K, N, D).

        Output step k depends on tokens, chunks and states of steps <= k only (step-causal mask).
        """
        self._check_tokens(tokens)
        tokens = self._cast(tokens)
        b, k = tokens.shape[:2]
        actions = self.action_vectors(chunks)
        if actions.shape[:2] != (b, k):
            raise DataError(f"expected one chunk per step, (B={b}, K={k}, ...), found chunks {tuple(chunks.shape)}")
        return self._step(tokens, actions, self._check_states(states, b, k), self._check_extrinsics(extrinsics, b, k))

    def features_from_tokens(
        self,
        tokens: torch.Tensor,
        chunks: torch.Tensor,
        states: torch.Tensor | None = None,
        extrinsics: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """Pooled last-step latents of encoded tokens: (B, K, N, D), (B, K, Hc, A) -> {"hidden", "predicted"}: (B, D).

        "hidden" is the pooled (layer-normed) encoder latent of the last frame, "predicted" the pooled
        prediction after the last chunk with the whole window as context.
        """
        if tokens.ndim == 4 and tokens.shape[1] > self.context_len:
            raise DataError(
                f"window of {tokens.shape[1]} steps is longer than context_len={self.context_len}; "
                "pass the last context_len calls"
            )
        predicted = self.predict(tokens, chunks, states, extrinsics)
        return {"hidden": self.pool(tokens[:, -1]), "predicted": self.pool(predicted[:, -1])}

    @property
    def pooled_dim(self) -> int:
        """Width of z_h / z_p: g²·D (D for the paper's global mean, g = 1)."""
        return int(self.pool_grid) ** 2 * int(self.feature_dim)

    def pool(self, tokens: torch.Tensor) -> torch.Tensor:
        """Mean over patches (..., N, D) -> (..., D), or over each cell of a g x g grid -> (..., g²·D)."""
        g = self.pool_grid
        if g == 1:
            return tokens.mean(dim=-2)
        gh, gw = self.grid
        lead, d = tokens.shape[:-2], tokens.shape[-1]
        # Tokens are row-major over the patch grid; cell (i, j) averages an (gh/g) x (gw/g) block of patches.
        cells = tokens.reshape(*lead, g, gh // g, g, gw // g, d).mean(dim=(-4, -2))  # (..., g, g, D)
        return cells.reshape(*lead, g * g * d)

    def features(
        self,
        frames: torch.Tensor,
        chunks: torch.Tensor,
        states: torch.Tensor | None = None,
        extrinsics: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """Pooled last-step latents: (B, K, 3, h, w) or uint8 (B, K, H, W, 3), (B, K, Hc, A) -> 2 x (B, D)."""
        return self.features_from_tokens(self.encode(frames), chunks, states, extrinsics)

    def worker_preprocessor(self) -> FramePreprocessor:
        """Resize + centre-crop + normalise in the loader workers (picklable, holds no weights)."""
        return FramePreprocessor(int(self.img_size), float(self.crop_ratio))

    def load_trained_weights(self, path: str) -> None:
        """AC-predictor weights (and saved encoder weights, if any) from a `foresight fit` checkpoint or an
        official V-JEPA 2-AC file ("predictor" key), strictly."""
        ckpt = read_checkpoint(path)
        key = "state_dict" if "state_dict" in ckpt else "predictor"
        load_predictor_checkpoint(self.predictor, path, key=key)
        if key == "state_dict":
            prefix = "backbone.encoder."
            encoder_state = {k[len(prefix) :]: v for k, v in ckpt["state_dict"].items() if k.startswith(prefix)}
            if encoder_state:
                # A tiny random encoder is saved with the predictor: extraction must see the same weights.
                load_into(self.encoder, encoder_state, path, "encoder (saved with the predictor)")

    def training_losses(
        self,
        tokens: torch.Tensor | dict,
        chunks: torch.Tensor | None = None,
        states: torch.Tensor | None = None,
        rollout_steps: int = 2,
        extrinsics: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """Teacher-forcing + rollout L1 (spec §5.3) on a clip of K encoded frames.

        tokens (B, K, N, D) from :meth:`encode` (already layer-normed), or the batch dict {"tokens", "chunks",
        "states", "extrinsics"} of the Backbone contract; chunks (B, K-1, Hc, A) or
        (B, K, Hc, A) (the last chunk has no target and is ignored), states (B, K, S) ->
        {"loss", "loss_tf", "loss_ar", "loss_ar_steps" (rollout_steps,), "z_tf" (B, K-1, N, D),
         "z_ar" (B, rollout_steps, N, D)}.
        """
        if isinstance(tokens, dict):  # contract v2: training_losses(batch)
            batch = tokens
            tokens, chunks, states = batch["tokens"], batch["chunks"], batch.get("states")
            extrinsics = batch.get("extrinsics", extrinsics)
        self._check_tokens(tokens)
        tokens = self._cast(tokens)
        b, k = tokens.shape[:2]
        if chunks.ndim == 4 and chunks.shape[:2] == (b, k):
            chunks = chunks[:, :-1]
        if chunks.ndim != 4 or chunks.shape[:2] != (b, k - 1):
            raise DataError(
                f"expected chunks (B={b}, K-1={k - 1} or K={k}, Hc, A) for a {k}-frame clip, "
                f"found {tuple(chunks.shape)}"
            )
        actions = self.action_vectors(chunks)
        return ac_training_losses(
            self._step,
            tokens,
            actions,
            self._check_states(states, b, k),
            self._check_extrinsics(extrinsics, b, k),
            rollout_steps=rollout_steps,
        )
