"""Plain nn.Modules of the baselines (no Lightning): SAFE's MLP and LSTM, a ConditionalUnet1D-style network
(FAIL-Detect's flow and RND nets), ReDiffuser-style RND MLPs and the Gauge-style Gaussian world model.

Re-implemented from the descriptions in specs/baselines.md; layer structure follows them, code is our own.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

from foresight_pl.errors import ConfigError


class SafeMLP(nn.Module):
    """SAFE-MLP's per-call failure probability p(t) = σ(MLP(x_t)): (B, T, D) -> (B, T)."""

    def __init__(self, input_dim: int, hidden_dim: int = 256, num_layers: int = 2) -> None:
        super().__init__()
        if num_layers < 1:
            raise ConfigError(f"safe_mlp num_layers: expected >= 1, found {num_layers}")
        layers: list[nn.Module] = []
        width = input_dim
        for _ in range(num_layers - 1):
            layers += [nn.Linear(width, hidden_dim), nn.ReLU()]
            width = hidden_dim
        layers.append(nn.Linear(width, 1))
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, T, D) -> p (B, T) in (0, 1)."""
        return torch.sigmoid(self.net(x).squeeze(-1))


class SafeLSTM(nn.Module):
    """SAFE-LSTM: 1-layer LSTM over the whole history, Linear, sigmoid: (B, T, D) -> p (B, T)."""

    def __init__(self, input_dim: int, hidden_dim: int = 256, num_layers: int = 1) -> None:
        super().__init__()
        self.lstm = nn.LSTM(input_dim, hidden_dim, num_layers=num_layers, batch_first=True)
        self.out = nn.Linear(hidden_dim, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, T, D) -> p (B, T); causal, so p(t) depends on x_0..x_t only."""
        h, _ = self.lstm(x)
        return torch.sigmoid(self.out(h).squeeze(-1))


# -- ConditionalUnet1D-style network -------------------------------------------------------------------


def sinusoidal_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """Transformer-style sinusoidal embedding of (integer) diffusion steps: (N,) -> (N, dim)."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=t.device, dtype=torch.float32) / max(half - 1, 1))
    arg = t.to(torch.float32)[:, None] * freqs[None, :]
    return torch.cat([arg.sin(), arg.cos()], dim=-1)


class _ConvBlock(nn.Sequential):
    def __init__(self, c_in: int, c_out: int, kernel: int, groups: int) -> None:
        super().__init__(nn.Conv1d(c_in, c_out, kernel, padding=kernel // 2), nn.GroupNorm(groups, c_out), nn.Mish())


class _ResBlock(nn.Module):
    """Two conv blocks with FiLM conditioning (bias, or scale and bias) in between, plus a residual."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel: int, groups: int, predict_scale: bool) -> None:
        super().__init__()
        self.block1 = _ConvBlock(c_in, c_out, kernel, groups)
        self.block2 = _ConvBlock(c_out, c_out, kernel, groups)
        self.predict_scale = predict_scale
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, c_out * (2 if predict_scale else 1)))
        self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        h = self.block1(x)
        f = self.film(cond)[:, :, None]
        if self.predict_scale:
            scale, bias = f.chunk(2, dim=1)
            h = scale * h + bias
        else:
            h = h + f
        return self.block2(h) + self.skip(x)


class UNet1D(nn.Module):
    """ConditionalUnet1D-style denoiser over a short sequence: x (N, H, C), step (N,), cond (N, G) -> (N, H, C).

    Down path of residual conv blocks (FiLM on a step embedding, concatenated with an optional global
    condition) with stride-2 down-sampling between levels, a middle, and an up path with skip connections.
    H must be a multiple of 2^(len(down_dims) − 1) (see :meth:`length_multiple`).
    """

    def __init__(
        self,
        input_dim: int,
        global_cond_dim: int = 0,
        down_dims: Sequence[int] = (256, 512, 1024),
        kernel_size: int = 5,
        n_groups: int = 8,
        step_embed_dim: int = 128,
        cond_predict_scale: bool = False,
    ) -> None:
        super().__init__()
        dims = [int(d) for d in down_dims]
        bad = [d for d in dims if d % n_groups]
        if not dims or bad:
            raise ConfigError(f"UNet1D down_dims: expected widths divisible by n_groups={n_groups}, found {dims}")
        self.input_dim = input_dim
        self.step_embed_dim = step_embed_dim
        self.step_mlp = nn.Sequential(
            nn.Linear(step_embed_dim, 4 * step_embed_dim), nn.Mish(), nn.Linear(4 * step_embed_dim, step_embed_dim)
        )
        cond_dim = step_embed_dim + global_cond_dim
        args = (cond_dim, kernel_size, n_groups, cond_predict_scale)
        pairs = list(zip([input_dim, *dims[:-1]], dims))
        self.down = nn.ModuleList()
        for i, (a, b) in enumerate(pairs):
            last = i == len(pairs) - 1
            down = nn.Identity() if last else nn.Conv1d(b, b, 3, stride=2, padding=1)
            self.down.append(nn.ModuleList([_ResBlock(a, b, *args), _ResBlock(b, b, *args), down]))
        self.mid = nn.ModuleList([_ResBlock(dims[-1], dims[-1], *args), _ResBlock(dims[-1], dims[-1], *args)])
        self.up = nn.ModuleList()
        for a, b in reversed(pairs[1:]):
            # one up-sampling per level below the top, undoing the down path's halvings
            up = nn.ConvTranspose1d(a, a, 4, stride=2, padding=1)
            self.up.append(nn.ModuleList([_ResBlock(2 * b, a, *args), _ResBlock(a, a, *args), up]))
        self.final = nn.Sequential(
            _ConvBlock(dims[0], dims[0], kernel_size, n_groups), nn.Conv1d(dims[0], input_dim, 1)
        )
        self.n_levels = len(dims)

    @property
    def length_multiple(self) -> int:
        """H must be a multiple of this (one halving per level below the top)."""
        return 2 ** (self.n_levels - 1)

    def forward(self, x: torch.Tensor, step: torch.Tensor, cond: torch.Tensor | None = None) -> torch.Tensor:
        """x (N, H, C), step (N,) integer diffusion step, cond (N, G) or None -> (N, H, C)."""
        if x.shape[1] % self.length_multiple:
            raise ConfigError(f"UNet1D: sequence length {x.shape[1]} is not a multiple of {self.length_multiple}")
        c = self.step_mlp(sinusoidal_embedding(step, self.step_embed_dim))
        if cond is not None:
            c = torch.cat([c, cond], dim=-1)
        h = x.transpose(1, 2)
        skips = []
        for res1, res2, down in self.down:
            h = res2(res1(h, c), c)
            skips.append(h)
            h = down(h)
        for block in self.mid:
            h = block(h, c)
        for res1, res2, up in self.up:
            h = torch.cat([h, skips.pop()], dim=1)
            h = res2(res1(h, c), c)
            h = up(h)
        return self.final(h).transpose(1, 2)


# -- RND MLPs ------------------------------------------------------------------------------------------


def orthogonal_init(module: nn.Module, gain: float = math.sqrt(2.0)) -> nn.Module:
    """ReDiffuser's init: orthogonal weights with gain √2 and zero bias on every Linear/Conv layer."""
    for m in module.modules():
        if isinstance(m, nn.Linear | nn.Conv1d):
            nn.init.orthogonal_(m.weight, gain=gain)
            nn.init.zeros_(m.bias)
    return module


class RNDTarget(nn.Module):
    """Frozen random feature net f(x): (N, D) -> (N, K) (two LeakyReLU layers, then a linear map)."""

    def __init__(self, input_dim: int, hidden_dim: int = 256, out_dim: int = 128) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(input_dim, hidden_dim), nn.LeakyReLU(), nn.Linear(hidden_dim, hidden_dim), nn.LeakyReLU(),
            nn.Linear(hidden_dim, out_dim),
        )  # fmt: skip

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(N, D) -> (N, K)."""
        return self.net(x)


class RNDPredictor(nn.Module):
    """Trained predictor f̂(x) of the target's features, with ReDiffuser's deeper head: (N, D) -> (N, K)."""

    def __init__(self, input_dim: int, hidden_dim: int = 256, out_dim: int = 128) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(input_dim, hidden_dim), nn.LeakyReLU(), nn.Linear(hidden_dim, hidden_dim), nn.LeakyReLU(),
            nn.Linear(hidden_dim, out_dim), nn.ReLU(), nn.Linear(out_dim, out_dim),
        )  # fmt: skip

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(N, D) -> (N, K)."""
        return self.net(x)


# -- Gauge-style world model ---------------------------------------------------------------------------


class GaussianWorldModel(nn.Module):
    """History-conditioned Gaussian next-latent model: GRU over z_0..z_{t-1} -> mean, log-var of z_t.

    x (B, T, D) -> mean (B, T, D), log_var (B, T, D). Step t sees only z_{<t} (the input is shifted by one,
    with zeros at t = 0), so its prediction is causal and the surprise of z_t can be scored online.
    """

    def __init__(self, input_dim: int, hidden_dim: int = 128, min_log_var: float = -6.0) -> None:
        super().__init__()
        self.gru = nn.GRU(input_dim, hidden_dim, batch_first=True)
        self.out = nn.Linear(hidden_dim, 2 * input_dim)
        self.min_log_var = min_log_var

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, T, D) -> (mean, log_var), each (B, T, D), predicting x[:, t] from x[:, :t]."""
        shifted = torch.cat([torch.zeros_like(x[:, :1]), x[:, :-1]], dim=1)
        h, _ = self.gru(shifted)
        mean, log_var = self.out(h).chunk(2, dim=-1)
        return mean, log_var.clamp(min=self.min_log_var, max=6.0)
