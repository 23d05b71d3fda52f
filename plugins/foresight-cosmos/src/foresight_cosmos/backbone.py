"""CosmosACBackbone: Wan2.1 VAE (frozen encoder) + Cosmos-Predict2.5 AC DiT (sampled predictor) as a Backbone.

Token space: one latent frame of the VAE, normalised with the Wan per-channel mean/std, as N = h*w
tokens of D = 16 channels. `encode` gives the latent of each observed frame alone (= latent 0 of any
clip that starts with it: the VAE is causal). `predict` samples the future latent frames of the clip
that starts at frame k under chunk k and returns their mean over time per position, so pooling over
the tokens gives the spec's feature: mean over (T, H, W) of the predicted future latents (16-D).
The DiT conditions on one frame only, so step k depends on frame k and chunk k alone (trivially causal).
"""

from __future__ import annotations

from contextlib import nullcontext
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from foresight_cosmos import presets
from foresight_cosmos.action import action_rows
from foresight_cosmos.sampler import Solver, flow_matching_loss, sample, training_sigma
from foresight_pl.backbones.base import Backbone
from foresight_pl.errors import ConfigError, DataError

LATENT_STRIDE = 8  # Wan2.1 VAE: 8x spatial, 4x temporal compression


def preprocess_frames(frames: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """uint8 (..., H, W, 3) -> float (..., 3, h, w) in [-1, 1], resized (bilinear, antialiased) to `size`."""
    lead = frames.shape[:-3]
    x = frames.reshape(-1, *frames.shape[-3:]).permute(0, 3, 1, 2).float().div(127.5).sub(1.0)
    if tuple(x.shape[-2:]) != tuple(size):
        x = F.interpolate(x, size=tuple(size), mode="bilinear", antialias=True, align_corners=False).clamp(-1, 1)
    return x.reshape(*lead, 3, *size)


class CosmosFramePreprocessor:
    """Picklable preprocessing for loader workers: uint8 (K, H, W, 3) numpy -> float (K, 3, h, w) in [-1, 1]."""

    def __init__(self, size: tuple[int, int]) -> None:
        self.size = tuple(size)

    def __call__(self, frames: np.ndarray) -> torch.Tensor:
        return preprocess_frames(torch.from_numpy(np.ascontiguousarray(frames)), self.size)


class CosmosACBackbone(Backbone):
    """Cosmos-Predict2.5 action-conditioned world model behind the Backbone interface (entry point `cosmos_ac`).

    Args (keyword only):
        preset: DiT size: "2b" (the release) or "tiny" (random, CPU tests).
        vae_preset: VAE size: "wan2.1" or "tiny"; default "tiny" for the tiny DiT, else "wan2.1".
        variant: action MLP layout: "chunk" (one embedding per future latent frame; the released model),
            "global" (one embedding of the whole chunk), or "auto" (read from the checkpoint's fc1 width).
        action_dim: A, width of one action (the release: 7 = xyz, rpy deltas, gripper state).
        chunk_len: Hc, actions per chunk (the release: 12); a multiple of actions_per_latent.
        actions_per_latent: actions covered by one future latent frame (4 = the VAE's temporal stride).
        action_scale: multiplies the actions before the MLPs; a number or one per dimension (the release
            expects [20, 20, 20, 20, 20, 20, 1]).
        image_size: (H, W) the VAE sees; multiples of 16 (default: 64x64 tiny, 256x320 for 2b).
        solver: "unipc" (official, 35 steps), "euler", or "x0" (one DiT call, x0_hat = eps - v).
        num_steps: sampler steps for unipc / euler.
        shift: flow-schedule shift (5.0 = official) for sampling and training noise levels.
        seed: seed of the noise. Without an explicit generator every sample of every call uses the same
            noise (common random numbers), so predict is a deterministic function of its inputs: online and
            offline features agree and do not depend on batching.
        finetune: what trains: "lora" (adapters on lora_targets), "action" (the action MLPs only), "full"
            (the whole DiT), or "none" (frozen; extraction only).
        lora_rank / lora_alpha / lora_targets: the adapter (official: 32 / 32 / attention + MLP projections).
        train_action_mlps: with finetune "lora", train the action MLPs too (needed from the base V2W model).
        zero_init_actions: zero the action MLPs' last layers at build time (the DiT then equals the base
            Video2World model until they train); ignored when a checkpoint is loaded.
        context_file: safetensors file with the constant empty-prompt context (see foresight_cosmos.context);
            None uses a zero Reason1 embedding (a distribution shift for the released weights).
        checkpoint: official AC DiT file (`*_ema_bf16.pt`, keys `net.*`), converted key for key.
        vae_checkpoint: Wan2.1 VAE: a diffusers directory, or `Wan2.1_VAE.pth` / `tokenizer.pth` (with vae_config).
        vae_config: local diffusers VAE config directory for converting a single VAE file offline.
        lora_checkpoint: adapter safetensors written by `save_lora` (loaded after the adapter is added).
        context_len: window K of policy calls `features` accepts (the DiT itself uses the last one only).
    """

    #: predict samples noise: it takes `generator=`; without one the noise comes from `seed` (contract v2).
    stochastic = True
    #: training_losses returns {"loss", "loss_fm"} (logged as train/loss_fm, val/loss_fm).
    loss_keys = ("loss_fm",)

    def __init__(
        self,
        *,
        preset: str = "tiny",
        vae_preset: str | None = None,
        variant: Literal["chunk", "global", "auto"] = "chunk",
        action_dim: int = 7,
        chunk_len: int = 12,
        actions_per_latent: int = 4,
        action_scale: float | list[float] = 1.0,
        image_size: tuple[int, int] | None = None,
        solver: Solver = "unipc",
        num_steps: int = 35,
        shift: float = 5.0,
        seed: int = 0,
        finetune: Literal["lora", "action", "full", "none"] = "lora",
        lora_rank: int = 32,
        lora_alpha: float = 32.0,
        lora_targets: list[str] | None = None,
        train_action_mlps: bool = False,
        zero_init_actions: bool = False,
        context_file: str | None = None,
        checkpoint: str | None = None,
        vae_checkpoint: str | None = None,
        vae_config: str | None = None,
        lora_checkpoint: str | None = None,
        context_len: int = 1,
    ) -> None:
        super().__init__()
        from foresight_cosmos.context import projected_context, read_context
        from foresight_cosmos.convert import convert_state_dict, detect_variant, load_into_dit, read_official
        from foresight_cosmos.lora import DEFAULT_TARGETS, add_lora, load_lora
        from foresight_cosmos.model import action_in_features, build_dit, build_vae, load_vae, zero_action_output_

        dit_kwargs = presets.dit_preset(preset)
        vae_name = vae_preset or ("tiny" if preset == "tiny" else "wan2.1")
        vae_kwargs = presets.vae_preset(vae_name)
        size = tuple(image_size) if image_size is not None else ((64, 64) if preset == "tiny" else (256, 320))
        if len(size) != 2 or any(s % (LATENT_STRIDE * 2) for s in size):
            raise ConfigError(f"image_size must be (H, W) with multiples of 16 (VAE stride 8 x patch 2), found {size}")
        if min(action_dim, chunk_len, actions_per_latent, context_len) < 1 or chunk_len % actions_per_latent:
            raise ConfigError(
                f"need positive action_dim, chunk_len, actions_per_latent, context_len and chunk_len a multiple of "
                f"actions_per_latent; found {action_dim}, {chunk_len}, {actions_per_latent}, {context_len}"
            )
        if solver not in ("unipc", "euler", "x0"):
            raise ConfigError(f"solver must be 'unipc', 'euler' or 'x0', found {solver!r}")
        if solver != "x0" and num_steps < 1:
            raise ConfigError(f"num_steps must be >= 1 for solver {solver!r}, found {num_steps}")
        if finetune not in ("lora", "action", "full", "none"):
            raise ConfigError(f"finetune must be 'lora', 'action', 'full' or 'none', found {finetune!r}")
        scale = [float(action_scale)] * action_dim if isinstance(action_scale, (int, float)) else list(action_scale)
        if len(scale) != action_dim:
            raise ConfigError(f"action_scale has {len(scale)} entries, expected 1 or action_dim={action_dim}")

        official = read_official(checkpoint) if checkpoint else None
        if variant == "auto":
            if official is None:
                raise ConfigError(
                    "variant 'auto' reads the action layout from a checkpoint; set checkpoint or a variant"
                )
            variant = detect_variant(
                official, action_dim=action_dim, chunk_len=chunk_len, per_latent=actions_per_latent
            )
        if variant not in ("chunk", "global"):
            raise ConfigError(f"variant must be 'chunk', 'global' or 'auto', found {variant!r}")

        self.init_args = dict(
            preset=preset,
            vae_preset=vae_name,
            variant=variant,
            action_dim=action_dim,
            chunk_len=chunk_len,
            actions_per_latent=actions_per_latent,
            action_scale=scale,
            image_size=list(size),
            solver=solver,
            num_steps=num_steps,
            shift=shift,
            seed=seed,
            finetune=finetune,
            lora_rank=lora_rank,
            lora_alpha=lora_alpha,
            lora_targets=list(lora_targets or DEFAULT_TARGETS),
            train_action_mlps=train_action_mlps,
            zero_init_actions=zero_init_actions,
            context_file=context_file,
            checkpoint=checkpoint,
            vae_checkpoint=vae_checkpoint,
            vae_config=vae_config,
            lora_checkpoint=lora_checkpoint,
            context_len=context_len,
        )
        self.variant, self.solver, self.num_steps, self.shift, self.seed = variant, solver, num_steps, shift, seed
        self.finetune = finetune
        self.action_dim, self.chunk_len, self.actions_per_latent = action_dim, chunk_len, actions_per_latent
        self.num_latent_frames = 1 + chunk_len // actions_per_latent
        self.state_dim = None
        self.context_len = context_len
        self.image_size = size
        self.latent_hw = (size[0] // LATENT_STRIDE, size[1] // LATENT_STRIDE)
        self.tokens_per_frame = self.latent_hw[0] * self.latent_hw[1]
        self.feature_dim = int(vae_kwargs.get("z_dim", 16))
        self.checkpoint = checkpoint
        self.register_buffer("action_scale", torch.tensor(scale), persistent=False)

        # -- frozen encoder: the VAE ----------------------------------------------------------------------
        vae = load_vae(vae_checkpoint, vae_config) if vae_checkpoint else build_vae(vae_kwargs)
        vae.requires_grad_(False).eval()
        self.encoder = vae
        mean, std = vae.config.latents_mean, vae.config.latents_std
        self.register_buffer("latent_mean", torch.tensor(mean).view(1, -1, 1, 1, 1), persistent=False)
        self.register_buffer("latent_std", torch.tensor(std).view(1, -1, 1, 1, 1), persistent=False)

        # -- the AC DiT -----------------------------------------------------------------------------------
        action_in = action_in_features(variant, action_dim, chunk_len, actions_per_latent)
        with torch.device("meta") if official is not None else nullcontext():
            dit = build_dit(dit_kwargs, action_in=action_in, variant=variant)
        if official is not None:
            converted = convert_state_dict(official, where=str(checkpoint))
            own = dit.state_dict()
            converted = {k: v.to(own[k].dtype) if k in own else v for k, v in converted.items()}
            load_into_dit(dit, converted, where=str(checkpoint), assign=True)
        elif zero_init_actions:
            zero_action_output_(dit)
        # The constant context is projected once; the DiT then skips its 100352 -> 1024 projection per call.
        raw = read_context(context_file) if context_file else None
        ctx = projected_context(
            dit.crossattn_proj,
            dit_kwargs["crossattn_proj_in_channels"],
            dit_kwargs["encoder_hidden_states_channels"],
            raw,
        )
        # Persistent: a random tiny projection is not in the state dict once replaced, its context must be.
        self.register_buffer("context", ctx)
        dit.crossattn_proj = nn.Identity()

        dit.requires_grad_(False)
        if finetune == "lora":
            add_lora(dit, rank=lora_rank, alpha=lora_alpha, targets=self.init_args["lora_targets"])
            if lora_checkpoint:
                load_lora(dit, lora_checkpoint)
        elif finetune == "full":
            dit.requires_grad_(True)
        if finetune == "action" or (finetune == "lora" and train_action_mlps):
            dit.time_embed.action_embedder_B_D.requires_grad_(True)
            dit.time_embed.action_embedder_B_3D.requires_grad_(True)
        self.dit = dit

    # -- construction helpers -----------------------------------------------------------------------------
    @classmethod
    def tiny_for_tests(cls) -> CosmosACBackbone:
        """Tiny random DiT + VAE at 64x64 (64 tokens of 16 channels), chunks of 8 4-D actions, 8 Euler steps."""
        return cls(
            preset="tiny",
            action_dim=4,
            chunk_len=8,
            solver="euler",
            num_steps=8,
            lora_rank=4,
            lora_alpha=4.0,
            train_action_mlps=True,
            context_len=2,
        )

    def describe(self) -> dict[str, Any]:
        """JSON-ready description: {"backbone": "cosmos_ac", "class_path", "init_args"}."""
        return {
            "backbone": "cosmos_ac",
            "class_path": f"{type(self).__module__}.{type(self).__qualname__}",
            "init_args": dict(self.init_args),
        }

    def train(self, mode: bool = True) -> CosmosACBackbone:
        """Set train/eval mode; the frozen VAE stays in eval mode."""
        super().train(mode)
        self.encoder.eval()
        return self

    def parameter_groups(self) -> list[dict[str, Any]]:
        """Trainable parameters by role: [{"name": "lora" | "action" | "dit", "params": [(name, param), ...]}]."""
        groups: dict[str, list[tuple[str, nn.Parameter]]] = {}
        for name, p in self.named_parameters():
            if not p.requires_grad:
                continue
            role = "lora" if "lora_" in name else ("action" if ".action_embedder_" in name else "dit")
            groups.setdefault(role, []).append((name, p))
        return [{"name": k, "params": v} for k, v in groups.items()]

    def frozen_state_prefixes(self) -> tuple[str, ...]:
        """The DiT: its frozen base weights come back from `checkpoint` (or the seed), so `save_encoder: false`
        keeps only the adapters / action MLPs (and the context buffer) in checkpoints."""
        return ("dit.",)

    def worker_preprocessor(self) -> CosmosFramePreprocessor:
        """The preprocessing for loader workers (no weights travel)."""
        return CosmosFramePreprocessor(self.image_size)

    @property
    def _param(self) -> torch.Tensor:
        return self.latent_mean

    # -- inputs -------------------------------------------------------------------------------------------
    def preprocess(self, frames: torch.Tensor) -> torch.Tensor:
        """uint8 (..., H, W, 3) -> float (..., 3, h, w) in [-1, 1] at image_size, on the model's device."""
        if frames.dtype != torch.uint8 or frames.shape[-1] != 3:
            raise DataError(
                f"preprocess expects uint8 frames (..., H, W, 3), found {frames.dtype} {tuple(frames.shape)}"
            )
        return preprocess_frames(frames.to(self._param.device), self.image_size)

    def _frames(self, frames: torch.Tensor) -> torch.Tensor:
        if frames.dtype == torch.uint8:
            frames = self.preprocess(frames)
        if frames.ndim != 5 or tuple(frames.shape[-3:]) != (3, *self.image_size):
            raise DataError(
                f"expected frames (B, K, 3, {self.image_size[0]}, {self.image_size[1]}) in [-1, 1] or uint8 "
                f"(B, K, H, W, 3), found {frames.dtype} {tuple(frames.shape)}"
            )
        return frames.to(self._param.device, torch.float32)

    def _check_chunks(self, chunks: torch.Tensor, lead: tuple[int, ...]) -> torch.Tensor:
        if chunks.ndim != 4 or tuple(chunks.shape) != (*lead, self.chunk_len, self.action_dim):
            raise DataError(
                f"expected action chunks {(*lead, self.chunk_len, self.action_dim)} (B, K, chunk_len, action_dim), "
                f"found {tuple(chunks.shape)}"
            )
        return chunks.to(self._param.device, torch.float32)

    def _check_tokens(self, tokens: torch.Tensor) -> torch.Tensor:
        if tokens.ndim != 4 or tuple(tokens.shape[2:]) != (self.tokens_per_frame, self.feature_dim):
            raise DataError(
                f"expected tokens (B, K, N={self.tokens_per_frame}, D={self.feature_dim}), found {tuple(tokens.shape)}"
            )
        return tokens.to(self._param.device, torch.float32)

    # -- latents <-> tokens -------------------------------------------------------------------------------
    def tokens_to_latent(self, tokens: torch.Tensor) -> torch.Tensor:
        """(n, N, D) -> (n, D, 1, h, w)."""
        h, w = self.latent_hw
        return tokens.transpose(1, 2).reshape(tokens.shape[0], self.feature_dim, 1, h, w)

    @staticmethod
    def latent_to_tokens(latent: torch.Tensor) -> torch.Tensor:
        """(n, D, h, w) -> (n, N, D)."""
        return latent.flatten(2).transpose(1, 2)

    # -- encoder ------------------------------------------------------------------------------------------
    @torch.no_grad()
    def encode_video(self, video: torch.Tensor) -> torch.Tensor:
        """Normalised VAE posterior mean of clips: (n, 3, F, h, w) in [-1, 1] -> (n, 16, 1 + (F-1)/4, h/8, w/8)."""
        mu = self.encoder.encode(video).latent_dist.mean
        return (mu - self.latent_mean) / self.latent_std

    def encode(self, frames: torch.Tensor) -> torch.Tensor:
        """Each frame alone through the frozen VAE: (B, K, 3, H, W) or uint8 (B, K, H, W, 3) -> (B, K, N, 16)."""
        x = self._frames(frames)
        b, k = x.shape[:2]
        z = self.encode_video(x.flatten(0, 1)[:, :, None])  # (B*K, 16, 1, h, w)
        return self.latent_to_tokens(z[:, :, 0]).view(b, k, self.tokens_per_frame, self.feature_dim)

    # -- the DiT ------------------------------------------------------------------------------------------
    def _dit_fn(self, rows: torch.Tensor):
        """The velocity function of one batch of clips conditioned on action rows (n, R, in)."""
        t = self.num_latent_frames
        h, w = self.latent_hw

        def call(x: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
            n = x.shape[0]
            cond = torch.zeros(n, 1, t, h, w, device=x.device, dtype=x.dtype)
            cond[:, :, 0] = 1.0
            pad = torch.zeros(1, 1, h, w, device=x.device, dtype=x.dtype)
            timestep = sigma.view(n, 1, 1, 1, 1).expand(n, 1, t, 1, 1)
            with self.dit.time_embed.conditioned(rows, t):
                return self.dit(
                    x,
                    timestep,
                    self.context.expand(n, -1, -1).to(x.dtype),
                    condition_mask=cond,
                    padding_mask=pad,
                    fps=None,
                    return_dict=False,
                )[0]

        return call

    def action_inputs(self, chunks: torch.Tensor) -> torch.Tensor:
        """Scaled action MLP inputs: (n, Hc, A) -> (n, R, in) (R = future latent frames, or 1 for global)."""
        return action_rows(chunks * self.action_scale, self.variant, self.actions_per_latent)

    def noise(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """Initial noise (n, 16, T, h, w): one `seed` draw shared by all (common random numbers) or from `generator`."""
        shape = (self.feature_dim, self.num_latent_frames, *self.latent_hw)
        if generator is None:
            gen = torch.Generator().manual_seed(self.seed)
            return torch.randn(1, *shape, generator=gen).to(self._param.device).expand(n, *shape)
        return torch.randn(n, *shape, generator=generator, device=generator.device).to(self._param.device)

    def sample_clip(
        self,
        z0: torch.Tensor,
        chunks: torch.Tensor,
        *,
        generator: torch.Generator | None = None,
        solver: Solver | None = None,
        num_steps: int | None = None,
    ) -> torch.Tensor:
        """Sampled latent clip: z0 (n, 16, 1, h, w), chunks (n, Hc, A) -> (n, 16, T, h, w) with frame 0 == z0."""
        rows = self.action_inputs(chunks)
        return sample(
            self._dit_fn(rows),
            z0,
            self.noise(z0.shape[0], generator),
            solver=solver or self.solver,
            num_steps=num_steps or self.num_steps,
            shift=self.shift,
        )

    def predict(
        self,
        tokens: torch.Tensor,
        chunks: torch.Tensor,
        states: torch.Tensor | None = None,
        *,
        generator: torch.Generator | None = None,
        solver: Solver | None = None,
        num_steps: int | None = None,
    ) -> torch.Tensor:
        """Mean of the sampled future latents per position: (B, K, N, 16), (B, K, Hc, A) -> (B, K, N, 16).

        generator: per-sample noise (None: the shared `seed` noise); solver / num_steps override the
        configured sampler for this call.
        """
        tokens = self._check_tokens(tokens)
        b, k = tokens.shape[:2]
        chunks = self._check_chunks(chunks, (b, k))
        z0 = self.tokens_to_latent(tokens.flatten(0, 1))
        clip = self.sample_clip(z0, chunks.flatten(0, 1), generator=generator, solver=solver, num_steps=num_steps)
        future = clip[:, :, 1:].mean(dim=2)  # (B*K, 16, h, w)
        return self.latent_to_tokens(future).view(b, k, self.tokens_per_frame, self.feature_dim)

    def features_from_tokens(
        self, tokens: torch.Tensor, chunks: torch.Tensor, states: torch.Tensor | None = None
    ) -> dict[str, torch.Tensor]:
        """Pooled latents of the last step; only the last step is sampled (each step depends on itself only)."""
        pred = self.predict(tokens[:, -1:], chunks[:, -1:], None)
        return {"hidden": self.pool(tokens[:, -1]), "predicted": self.pool(pred[:, 0])}

    # -- training -----------------------------------------------------------------------------------------
    def training_losses(
        self,
        tokens: torch.Tensor | dict[str, Any],
        chunks: torch.Tensor | None = None,
        states: torch.Tensor | None = None,
        rollout_steps: int = 2,
        generator: torch.Generator | None = None,
    ) -> dict[str, torch.Tensor]:
        """Flow matching on consecutive calls: {"tokens" (B, K, N, 16), "chunks" (B, K, Hc, A)} -> {"loss", "loss_fm"}.

        For every k < K-1 the clip starts at frame k's latent and every future latent frame has the target
        latent of frame k+1 (rollout shards hold one frame per policy call; see docs/plugins.md). sigma is
        logit-normal with the flow shift, noise Gaussian; `generator` fixes both. rollout_steps is unused
        (no autoregressive rollout in this objective). Also accepts (tokens, chunks, states) positionally.
        """
        if isinstance(tokens, dict):
            batch = tokens
            tokens, chunks = batch["tokens"], batch["chunks"]
        tokens = self._check_tokens(tokens)
        b, k = tokens.shape[:2]
        if k < 2:
            raise DataError(f"the Cosmos training loss needs clips of >= 2 calls, found K={k}")
        chunks = self._check_chunks(chunks, (b, k))
        t = self.num_latent_frames
        z0 = self.tokens_to_latent(tokens[:, :-1].flatten(0, 1))
        z1 = self.tokens_to_latent(tokens[:, 1:].flatten(0, 1))
        x0 = torch.cat([z0, z1.expand(-1, -1, t - 1, -1, -1)], dim=2)
        n = x0.shape[0]
        device = self._param.device
        sigma = training_sigma(n, shift=self.shift, generator=generator, device=device if generator is None else None)
        eps = torch.randn(x0.shape, generator=generator, device=device if generator is None else None)
        rows = self.action_inputs(chunks[:, :-1].flatten(0, 1))
        loss = flow_matching_loss(self._dit_fn(rows), x0, sigma.to(device), eps.to(device))
        return {"loss": loss, "loss_fm": loss.detach()}
