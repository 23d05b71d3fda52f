"""LeWMBackbone: LeWorldModel behind the Backbone interface, encoder and predictor trained together.

Token space: one token per frame (N = 1), the projected CLS embedding; `predict` returns the projected
predictor output in the same space, so `hidden` (z_h) and `predicted` (z_p) are comparable and surprise
compares z_p(t-1) with z_h(t). Unlike V-JEPA 2 the encoder trains (``trains_encoder = True``): the objective
`training_losses` takes the clip's frames, not encoded tokens.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Any, Literal

import torch
import torch.nn.functional as F

from foresight_pl.backbones.base import Backbone
from foresight_pl.backbones.lewm.modules import ActionEmbedder, ARPredictor, BatchNormMLP, LeWMEncoder, ViT
from foresight_pl.backbones.lewm.presets import lewm_preset
from foresight_pl.backbones.lewm.sigreg import random_directions, sigreg
from foresight_pl.backbones.vjepa2.preprocess import FramePreprocessor, preprocess_frames
from foresight_pl.errors import ConfigError, DataError


@dataclass(frozen=True)
class LeWMConfig:
    """Every option of :class:`LeWMBackbone` once; :meth:`resolved` fills the preset's sizes and checks them."""

    preset: str = "cpu"
    action_dim: int = 4
    chunk_len: int = 8
    context_len: int = 4
    img_size: int | None = None
    patch_size: int | None = None
    width: int | None = None
    depth: int | None = None
    heads: int | None = None
    mlp_dim: int | None = None
    projector_hidden: int | None = None
    predictor_depth: int | None = None
    predictor_heads: int | None = None
    predictor_dim_head: int | None = None
    predictor_mlp_dim: int | None = None
    action_smoothed_dim: int = 10
    dropout: float = 0.1
    sigreg_weight: float = 0.09
    sigreg_projections: int = 1024
    sigreg_knots: int = 17
    checkpoint: str | None = None

    def resolved(self) -> LeWMConfig:
        """A copy with every size filled from the preset, after checking them (ConfigError)."""
        size = asdict(lewm_preset(self.preset))
        filled = {k: (size[k] if getattr(self, k) is None else getattr(self, k)) for k in size}
        cfg = replace(self, **filled)
        if min(cfg.action_dim, cfg.chunk_len, cfg.context_len) < 1:
            raise ConfigError(
                f"action_dim, chunk_len and context_len must be >= 1, found {cfg.action_dim}, {cfg.chunk_len}, "
                f"{cfg.context_len}"
            )
        if cfg.img_size % cfg.patch_size:
            raise ConfigError(f"img_size {cfg.img_size} is not a multiple of patch_size {cfg.patch_size}")
        if cfg.width % cfg.heads:
            raise ConfigError(f"width {cfg.width} is not divisible by heads {cfg.heads}")
        if cfg.sigreg_weight < 0 or cfg.sigreg_projections < 1 or cfg.sigreg_knots < 2:
            raise ConfigError(
                f"expected sigreg_weight >= 0, sigreg_projections >= 1, sigreg_knots >= 2, found {cfg.sigreg_weight}, "
                f"{cfg.sigreg_projections}, {cfg.sigreg_knots}"
            )
        if not 0 <= cfg.dropout < 1:
            raise ConfigError(f"dropout must be in [0, 1), found {cfg.dropout}")
        return cfg


class LeWMBackbone(Backbone):
    """LeWorldModel (arXiv 2603.19312): ViT + CLS + BatchNorm projector, action embedder, AdaLN-zero causal
    predictor + pred_proj, trained end to end with prediction MSE + λ·SIGReg (docs/backbones.md).

    Args (keyword only): preset (vit_tiny = official, cpu, tiny); action_dim, chunk_len (one call's chunk,
    flattened, is one action vector); context_len (the predictor's window = its learned positions); sizes
    overriding the preset (img_size, patch_size, width, depth, heads, mlp_dim, projector_hidden,
    predictor_depth, predictor_heads, predictor_dim_head, predictor_mlp_dim); action_smoothed_dim (the action
    embedder's Conv1d width, official 10); dropout (predictor);
    sigreg_weight λ, sigreg_projections, sigreg_knots; checkpoint: an official ``*_weights.ckpt`` state dict.
    """

    trains_encoder = True
    loss_keys = ("loss_pred", "loss_sigreg", "loss_pred_copy_last", "loss_pred_vs_copy_last")

    def __init__(
        self,
        *,
        preset: str = "cpu",
        action_dim: int | Literal["auto"] = 4,
        chunk_len: int | Literal["auto"] = 8,
        context_len: int = 4,
        img_size: int | None = None,
        patch_size: int | None = None,
        width: int | None = None,
        depth: int | None = None,
        heads: int | None = None,
        mlp_dim: int | None = None,
        projector_hidden: int | None = None,
        predictor_depth: int | None = None,
        predictor_heads: int | None = None,
        predictor_dim_head: int | None = None,
        predictor_mlp_dim: int | None = None,
        action_smoothed_dim: int = 10,
        dropout: float = 0.1,
        sigreg_weight: float = 0.09,
        sigreg_projections: int = 1024,
        sigreg_knots: int = 17,
        checkpoint: str | None = None,
    ) -> None:
        super().__init__()
        if "auto" in (action_dim, chunk_len):
            raise ConfigError(
                "action_dim / chunk_len 'auto' is read from the shards' index.json by `foresight fit|extract` "
                "before the backbone is built; in Python pass numbers"
            )
        cfg = LeWMConfig(
            preset=preset, action_dim=action_dim, chunk_len=chunk_len, context_len=context_len, img_size=img_size,
            patch_size=patch_size, width=width, depth=depth, heads=heads, mlp_dim=mlp_dim,
            projector_hidden=projector_hidden, predictor_depth=predictor_depth, predictor_heads=predictor_heads,
            predictor_dim_head=predictor_dim_head, predictor_mlp_dim=predictor_mlp_dim,
            action_smoothed_dim=action_smoothed_dim, dropout=dropout,
            sigreg_weight=sigreg_weight, sigreg_projections=sigreg_projections, sigreg_knots=sigreg_knots,
            checkpoint=checkpoint,
        ).resolved()  # fmt: skip
        self.config = cfg
        self.init_args = asdict(LeWMConfig(**{**asdict(cfg), "preset": preset}))
        self.preset, self.checkpoint = cfg.preset, cfg.checkpoint
        self.action_dim, self.chunk_len, self.context_len = int(cfg.action_dim), int(cfg.chunk_len), cfg.context_len
        self.state_dim = None
        self.img_size = cfg.img_size
        self.image_size = (cfg.img_size, cfg.img_size)
        self.tokens_per_frame = 1
        self.feature_dim = cfg.width
        self.sigreg_weight, self.sigreg_projections, self.sigreg_knots = (
            cfg.sigreg_weight, cfg.sigreg_projections, cfg.sigreg_knots,
        )  # fmt: skip
        d = cfg.width
        vit = ViT(img_size=cfg.img_size, patch_size=cfg.patch_size, dim=d, depth=cfg.depth, heads=cfg.heads,
                  mlp_dim=cfg.mlp_dim)  # fmt: skip
        self.encoder = LeWMEncoder(vit, BatchNormMLP(d, cfg.projector_hidden, d))
        self.action_encoder = ActionEmbedder(self.chunk_len * self.action_dim, d, cfg.action_smoothed_dim)
        self.predictor = ARPredictor(
            num_frames=cfg.context_len, dim=d, width=d, depth=cfg.predictor_depth, heads=cfg.predictor_heads,
            dim_head=cfg.predictor_dim_head, mlp_dim=cfg.predictor_mlp_dim, dropout=cfg.dropout,
        )  # fmt: skip
        self.pred_proj = BatchNormMLP(d, cfg.projector_hidden, d)
        if cfg.checkpoint:
            from foresight_pl.backbones.lewm.checkpoint import load_official_weights

            load_official_weights(self, cfg.checkpoint)

    @classmethod
    def tiny_for_tests(cls) -> LeWMBackbone:
        """The `tiny` preset (32 px, width 32, 1 + 1 layers, 3-call window) after one AdamW step on random clips.

        AdaLN-zero makes an untrained predictor ignore its actions (zero modulation); one real training step
        moves the modulation off zero, so the contract's check that chunk k reaches prediction k is meaningful.
        """
        bb = cls(preset="tiny", action_dim=4, chunk_len=3, context_len=3, sigreg_projections=64)
        gen = torch.Generator().manual_seed(0)
        frames = torch.rand(4, 3, 3, 32, 32, generator=gen)
        chunks = torch.randn(4, 3, 3, 4, generator=gen)
        params = [p for g in bb.parameter_groups() for _, p in g["params"]]
        opt = torch.optim.AdamW(params, lr=1e-2)
        bb.train()
        bb.training_losses({"frames": frames, "chunks": chunks, "states": None})["loss"].backward()
        opt.step()
        bb.zero_grad(set_to_none=True)
        return bb.eval()

    def describe(self) -> dict:
        """JSON-ready description: {"backbone": "lewm", "class_path", "init_args"}."""
        return {
            "backbone": "lewm",
            "class_path": f"{type(self).__module__}.{type(self).__qualname__}",
            "init_args": dict(self.init_args),
        }

    @property
    def device(self) -> torch.device:
        """Device of the model's parameters."""
        return self.encoder.vit.cls_token.device

    @property
    def dtype(self) -> torch.dtype:
        """Floating dtype of the model's parameters."""
        return self.encoder.vit.cls_token.dtype

    # -- inputs ---------------------------------------------------------------------------------------
    def preprocess(self, frames: torch.Tensor) -> torch.Tensor:
        """uint8 (..., H, W, 3) -> ImageNet-normalised (..., 3, img_size, img_size) on the model's device."""
        return preprocess_frames(frames, self.img_size, 1.0, device=self.device, dtype=self.dtype)

    def worker_preprocessor(self) -> FramePreprocessor:
        """Resize + normalise in the loader workers (picklable, holds no weights)."""
        return FramePreprocessor(int(self.img_size), 1.0)

    def _frames(self, frames: torch.Tensor) -> torch.Tensor:
        frames = self.model_input(frames)
        if frames.ndim != 5 or tuple(frames.shape[-3:]) != (3, self.img_size, self.img_size):
            raise DataError(
                f"expected frames (B, K, 3, {self.img_size}, {self.img_size}) or uint8 (B, K, H, W, 3), found "
                f"shape {tuple(frames.shape)} dtype {frames.dtype}"
            )
        return frames.to(self.dtype)

    def action_vectors(self, chunks: torch.Tensor) -> torch.Tensor:
        """One action vector per call, the flattened chunk: (B, K, Hc, A) -> (B, K, Hc·A)."""
        if chunks.ndim != 4 or tuple(chunks.shape[-2:]) != (self.chunk_len, self.action_dim):
            raise DataError(
                f"expected action chunks (B, K, chunk_len={self.chunk_len}, action_dim={self.action_dim}), "
                f"found shape {tuple(chunks.shape)}"
            )
        return chunks.to(self.dtype).flatten(-2)

    # -- the model --------------------------------------------------------------------------------------
    def embed(self, frames: torch.Tensor) -> torch.Tensor:
        """Projected CLS embeddings with gradients: preprocessed (B, K, 3, H, W) -> (B, K, D)."""
        b, k = frames.shape[:2]
        return self.encoder(frames.flatten(0, 1)).view(b, k, self.feature_dim)

    def predict_embeddings(self, emb: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """The predicted next embeddings: (B, T, D), flattened chunks (B, T, Hc·A) -> (B, T, D), T <= context_len."""
        if emb.shape[1] > self.context_len:
            raise DataError(
                f"window of {emb.shape[1]} calls is longer than context_len={self.context_len} (the predictor's "
                "learned positions); pass the last context_len calls"
            )
        return self.pred_proj(self.predictor(emb, self.action_encoder(actions)))

    def encode(self, frames: torch.Tensor) -> torch.Tensor:
        """Embedding of every frame, no gradients: (B, K, 3, H, W) or uint8 (B, K, H, W, 3) -> (B, K, 1, D)."""
        with torch.no_grad():
            return self.embed(self._frames(frames))[:, :, None]

    def predict(self, tokens: torch.Tensor, chunks: torch.Tensor, states: torch.Tensor | None = None) -> torch.Tensor:
        """Predicted embedding after each chunk: (B, K, 1, D), (B, K, Hc, A) -> (B, K, 1, D) (causal over calls)."""
        if tokens.ndim != 4 or tuple(tokens.shape[-2:]) != (1, self.feature_dim):
            raise DataError(f"expected tokens (B, K, 1, D={self.feature_dim}), found {tuple(tokens.shape)}")
        actions = self.action_vectors(chunks)
        if actions.shape[:2] != tokens.shape[:2]:
            raise DataError(f"expected one chunk per call {tuple(tokens.shape[:2])}, found {tuple(chunks.shape)}")
        return self.predict_embeddings(tokens[:, :, 0].to(self.dtype), actions)[:, :, None]

    # -- training -------------------------------------------------------------------------------------
    def parameter_groups(self) -> list[dict[str, Any]]:
        """Everything trains: "encoder" (ViT + projector) and "predictor" (action encoder, predictor, pred_proj)."""
        enc = [(f"encoder.{n}", p) for n, p in self.encoder.named_parameters()]
        rest = [(n, p) for n, p in self.named_parameters() if not n.startswith("encoder.")]
        return [{"name": "encoder", "params": enc}, {"name": "predictor", "params": rest}]

    def training_losses(self, batch: dict[str, Any], *, rollout_steps: int = 2) -> dict[str, torch.Tensor]:
        """Prediction MSE + λ·SIGReg on a clip {"frames" (B, K, 3, H, W), "chunks" (B, K or K-1, Hc, A)} ->
        {"loss", "loss_pred", "loss_sigreg", "loss_pred_copy_last", "loss_pred_vs_copy_last", "targets" (B, K, 1, D)
        detached}. The ratio is what checkpoints are chosen by: the embedding space moves during training, so
        the raw MSE of two epochs is not comparable, its ratio to copy-last in the same space is.

        The prediction at call t (from calls <= t and chunk t) is compared with the embedding of frame t + 1,
        no stop-gradient (the official objective); SIGReg over each call's batch of embeddings, fresh random
        directions every call. `rollout_steps` is not used (one-step prediction only).
        """
        if batch.get("frames") is None:
            raise DataError(
                "LeWM trains its encoder: training_losses needs the clip's frames (batch['frames']), not encoded "
                "tokens (a token cache cannot train it)"
            )
        emb = self.embed(self._frames(batch["frames"]))  # (B, K, D)
        b, k, d = emb.shape
        chunks = batch["chunks"]
        if chunks.ndim != 4 or chunks.shape[:2] not in ((b, k), (b, k - 1)):
            raise DataError(
                f"expected chunks (B={b}, K={k} or K-1, Hc, A) for a {k}-call clip, found {tuple(chunks.shape)}"
            )
        pred = self.predict_embeddings(emb[:, :-1], self.action_vectors(chunks[:, : k - 1]))
        loss_pred = F.mse_loss(pred, emb[:, 1:])
        directions = random_directions(d, self.sigreg_projections, device=emb.device, dtype=emb.dtype)
        loss_sigreg = sigreg(emb.transpose(0, 1), directions, knots=self.sigreg_knots)
        with torch.no_grad():
            copy = F.mse_loss(emb[:, :-1], emb[:, 1:])
        return {
            "loss": loss_pred + self.sigreg_weight * loss_sigreg,
            "loss_pred": loss_pred,
            "loss_sigreg": loss_sigreg,
            "loss_pred_copy_last": copy,
            "loss_pred_vs_copy_last": loss_pred.detach() / copy.clamp_min(1e-12),
            "targets": emb.detach()[:, :, None],
        }
