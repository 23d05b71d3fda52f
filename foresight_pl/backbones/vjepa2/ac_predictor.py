"""The V-JEPA 2-AC action-conditioned predictor (spec §3): step-causal transformer over frame tokens.

Each step t contributes [action_t, state_t (optional), extrinsics_t (optional), patch tokens of frame t]; a
token may attend to every token of its own and earlier steps. Output block t predicts frame t+1.
"""

from __future__ import annotations

import torch
from torch import nn

from foresight_pl.backbones.vjepa2.layers import Block, LayerNorm, init_vjepa_weights, run_blocks
from foresight_pl.backbones.vjepa2.presets import PredictorConfig, predictor_preset
from foresight_pl.backbones.vjepa2.rope import rope_tables, table_dtype


def step_causal_mask(steps: int, tokens_per_step: int, device: torch.device | str | None = None) -> torch.Tensor:
    """Bool "may attend" mask, allowed(q, k) iff step(k) <= step(q): () -> (steps*tps, steps*tps)."""
    step = torch.arange(steps * tokens_per_step, device=device) // tokens_per_step
    return step[None, :] <= step[:, None]


def interleaved_positions(
    steps: int, cond_tokens: int, height: int, width: int, device: torch.device | str | None = None
) -> torch.Tensor:
    """(t, row, col) of the interleaved sequence; conditioning tokens sit at (t, 0, 0): () -> (L, 3).

    Position (t, 0, 0) rotates only the temporal chunk (row/col angles are 0 -> cos 1, sin 0), which is
    exactly the reference's "conditioning tokens rotated in time only" (spec §3.4).
    """
    t = torch.arange(steps, device=device)
    i = torch.arange(height, device=device)
    j = torch.arange(width, device=device)
    patch = torch.stack(torch.meshgrid(t, i, j, indexing="ij"), dim=-1).reshape(steps, height * width, 3)
    cond = torch.zeros(steps, cond_tokens, 3, dtype=patch.dtype, device=device)
    cond[..., 0] = t[:, None]
    return torch.cat((cond, patch), dim=1).reshape(-1, 3)


class ACPredictor(nn.Module):
    """Frame tokens (B, T, N, D) + actions (B, T, Da) [+ states, extrinsics] -> predicted tokens (B, T, N, D).

    Output step t is the prediction of frame t+1's (layer-normed) encoder tokens from frames, actions and
    states up to t; it is returned *before* the non-affine layer norm the training loss applies.
    """

    def __init__(
        self,
        embed_dim: int = 1408,
        predictor_embed_dim: int = 1024,
        depth: int = 24,
        num_heads: int = 16,
        mlp_ratio: float = 4.0,
        action_dim: int = 7,
        state_dim: int | None = 7,
        extrinsics_dim: int | None = 6,
        use_extrinsics: bool = False,
        grid_size: tuple[int, int] = (16, 16),
        activation_checkpointing: bool = False,
        init_std: float = 0.02,
    ) -> None:
        super().__init__()
        if use_extrinsics and extrinsics_dim is None:
            raise ValueError("use_extrinsics=True needs an extrinsics_dim")
        self.embed_dim = embed_dim
        self.predictor_embed_dim = predictor_embed_dim
        self.num_heads = num_heads
        self.head_dim = predictor_embed_dim // num_heads
        self.action_dim = action_dim
        self.state_dim = state_dim
        self.extrinsics_dim = extrinsics_dim
        self.use_extrinsics = use_extrinsics
        self.grid_size = tuple(grid_size)
        self.activation_checkpointing = activation_checkpointing
        p = predictor_embed_dim
        self.predictor_embed = nn.Linear(embed_dim, p)
        self.action_encoder = nn.Linear(action_dim, p)
        self.state_encoder = nn.Linear(state_dim, p) if state_dim is not None else None
        # The reference always builds the extrinsics encoder (its weights are in the released file and the
        # predictor loads strictly), even when it is not used.
        self.extrinsics_encoder = nn.Linear(extrinsics_dim, p) if extrinsics_dim is not None else None
        hidden = int(p * mlp_ratio)
        self.predictor_blocks = nn.ModuleList(Block(p, num_heads, hidden) for _ in range(depth))
        self.predictor_norm = LayerNorm(p)
        self.predictor_proj = nn.Linear(p, embed_dim)
        self._mask_cache: dict[tuple, torch.Tensor] = {}
        if not any(prm.is_meta for prm in self.parameters()):
            init_vjepa_weights(self, self.predictor_blocks, std=init_std)

    @classmethod
    def from_config(cls, config: PredictorConfig | str, **overrides) -> ACPredictor:
        """Build from a preset name or a PredictorConfig; keyword overrides win."""
        cfg = predictor_preset(config) if isinstance(config, str) else config
        kwargs = dict(
            predictor_embed_dim=cfg.embed_dim, depth=cfg.depth, num_heads=cfg.num_heads, mlp_ratio=cfg.mlp_ratio
        )
        kwargs.update(overrides)
        return cls(**kwargs)

    @property
    def cond_tokens(self) -> int:
        """Conditioning tokens per step: action, state (if any), extrinsics (if used)."""
        return 1 + (self.state_encoder is not None) + bool(self.use_extrinsics)

    def _mask(self, steps: int, tokens_per_step: int, device: torch.device) -> torch.Tensor:
        # Built for the actual number of steps (no fixed capacity, unlike the reference's T_max slice).
        key = (steps, tokens_per_step, str(device))
        mask = self._mask_cache.get(key)
        if mask is None:
            if len(self._mask_cache) > 16:
                self._mask_cache.clear()
            mask = self._mask_cache[key] = step_causal_mask(steps, tokens_per_step, device)
        return mask

    def forward(
        self,
        x: torch.Tensor,
        actions: torch.Tensor,
        states: torch.Tensor | None = None,
        extrinsics: torch.Tensor | None = None,
        grid: tuple[int, int] | None = None,
    ) -> torch.Tensor:
        """(B, T, N, D) or (B, T*N, D), (B, T, Da), (B, T, Ds), (B, T, De) -> same layout as x.

        `grid` is the (Hp, Wp) patch grid of one frame (default: the build grid); RoPE positions are the raw
        row/column indices, which equals the reference on its build grid.
        """
        hp, wp = grid if grid is not None else self.grid_size
        hw = hp * wp
        flat = x.ndim == 3
        b = x.shape[0]
        if flat:
            if x.shape[1] % hw:
                raise ValueError(f"{x.shape[1]} tokens are not a whole number of {hp}x{wp} frames")
            x = x.view(b, x.shape[1] // hw, hw, x.shape[2])
        steps = x.shape[1]
        if x.shape[2] != hw:
            raise ValueError(f"expected {hw} tokens per frame for a {hp}x{wp} grid, found {x.shape[2]}")
        if actions.shape[:2] != (b, steps):
            raise ValueError(f"actions must be (B={b}, T={steps}, A), found {tuple(actions.shape)}")
        cond = [self.action_encoder(actions)]
        if self.state_encoder is not None:
            if states is None or states.shape[:2] != (b, steps):
                found = None if states is None else tuple(states.shape)
                raise ValueError(f"states must be (B={b}, T={steps}, S), found {found}")
            cond.append(self.state_encoder(states))
        if self.use_extrinsics:
            if extrinsics is None or extrinsics.shape[:2] != (b, steps):
                found = None if extrinsics is None else tuple(extrinsics.shape)
                raise ValueError(f"extrinsics must be (B={b}, T={steps}, E), found {found}")
            cond.append(self.extrinsics_encoder(extrinsics))
        z = self.predictor_embed(x)  # (B, T, HW, P)
        k = len(cond)
        # Per step: action, state, [extrinsics], then the frame's patches (spec §3.3).
        seq = torch.cat([c[:, :, None].to(z.dtype) for c in cond] + [z], dim=2).flatten(1, 2)
        positions = interleaved_positions(steps, k, hp, wp, device=x.device)
        cos, sin = rope_tables(positions, self.head_dim, table_dtype(seq.dtype))
        mask = self._mask(steps, k + hw, x.device)
        use_ckpt = self.activation_checkpointing and self.training
        seq = run_blocks(self.predictor_blocks, seq, cos[None, None], sin[None, None], mask, use_ckpt)
        out = seq.view(b, steps, k + hw, -1)[:, :, k:]  # drop the conditioning tokens
        out = self.predictor_proj(self.predictor_norm(out))
        return out.flatten(1, 2) if flat else out


@torch.no_grad()
def copy_last_init_(predictor: ACPredictor) -> ACPredictor:
    """Initialise so that output step t equals input frame t (the copy-last-frame predictor); returns predictor.

    predictor_embed = [I; 0] and predictor_proj = [I, 0] carry each patch token through the first D of the P
    residual dimensions; the last linear layer of every attention and MLP branch starts at zero, so the blocks
    add nothing until training moves them (their other weights keep the official random init, so gradients
    reach them from the first step). For layer-normed input tokens (B, T, N, D) the prediction after the
    feature layer norm is then the input up to the layer norms' eps: training starts *at* the copy-last
    baseline instead of having to learn identity through a random bottleneck first. Needs P >= D. Not the
    paper's from-scratch init (that is the default): an option for small predictors and short runs.
    """
    p, d = predictor.predictor_embed_dim, predictor.embed_dim
    if p < d:
        raise ValueError(f"copy_last init needs predictor width >= encoder width, found {p} < {d}")
    eye = torch.eye(d, dtype=predictor.predictor_embed.weight.dtype, device=predictor.predictor_embed.weight.device)
    predictor.predictor_embed.weight.zero_()
    predictor.predictor_embed.weight[:d] = eye
    predictor.predictor_embed.bias.zero_()
    predictor.predictor_proj.weight.zero_()
    predictor.predictor_proj.weight[:, :d] = eye
    predictor.predictor_proj.bias.zero_()
    for block in predictor.predictor_blocks:
        for branch_out in (block.attn.proj, block.mlp.fc2):
            branch_out.weight.zero_()
            branch_out.bias.zero_()
    return predictor
