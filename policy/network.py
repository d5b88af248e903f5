"""The stage-1 network in plain PyTorch: point-cloud encoder and per-action denoiser.

Encoder: per-point MLP -> scatter-mean into a dense coarse voxel grid -> 3-D residual
U-Net -> features gathered back to the points (trilinear) -> farthest-point tokens ->
a light Transformer. Denoiser: two tokens per action (one per point, with a learned
role embedding), AdaLN-zero timestep conditioning, self-attention only inside one
action and cross-attention to the point tokens. Every action is therefore a function
of its own noisy points, its own timestep and the shared cloud context only, so N
candidates (inference) or K + 1 labels (training) share one pass without leaking.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from policy.config import ModelConfig


def fourier(x: torch.Tensor, bands: int) -> torch.Tensor:
    """Coordinates (..., 3) -> (..., 3 + 6 * bands) with sin/cos octaves, for precise positions."""
    freqs = (2.0 ** torch.arange(bands, device=x.device, dtype=x.dtype)) * math.pi
    ang = x[..., None] * freqs
    return torch.cat([x, ang.sin().flatten(-2), ang.cos().flatten(-2)], dim=-1)


def table_frame(points: torch.Tensor, centre: torch.Tensor) -> torch.Tensor:
    """Normalised points (B, ..., 3) in the cloud's frame -> the same points in the table's frame (the
    cloud's normalised xy centre (B, 2) added back), for inputs whose target is fixed on the table."""
    shift = torch.cat([centre, torch.zeros_like(centre[:, :1])], dim=-1)
    return points + shift.reshape(shift.shape[0], *([1] * (points.dim() - 2)), 3)


def timestep_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal embedding of integer timesteps (...,) -> (..., dim)."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    ang = t.float()[..., None] * freqs
    return torch.cat([ang.sin(), ang.cos()], dim=-1)


@torch.no_grad()
def farthest_point_indices(xyz: torch.Tensor, m: int) -> torch.Tensor:
    """Farthest-point sampling, batched: (B, P, 3) -> (B, m) indices, starting at point 0 (deterministic).

    Coordinates are laid out (3, P) so each distance update is a few contiguous row
    operations. On CPU the loop runs in numpy (measured 2.3 ms vs 11 ms in torch for
    one 3000-point cloud: per-call overhead dominates); both paths do the same float32
    arithmetic in the same order and return identical indices.
    """
    if xyz.device.type == "cpu":
        return torch.from_numpy(_fps_numpy(xyz.numpy(), m))
    return _fps_torch(xyz, m)


def _fps_torch(xyz: torch.Tensor, m: int) -> torch.Tensor:
    b, p, _ = xyz.shape
    cols = xyz.transpose(1, 2).contiguous()
    out = torch.empty(b, m, dtype=torch.long, device=xyz.device)
    dist = torch.full((b, p), float("inf"), device=xyz.device, dtype=xyz.dtype)
    far = torch.zeros(b, 1, dtype=torch.long, device=xyz.device)
    tmp = torch.empty_like(cols)
    for i in range(m):
        out[:, i:i + 1] = far
        torch.sub(cols, torch.gather(cols, 2, far[:, None, :].expand(b, 3, 1)), out=tmp)
        tmp.square_()
        d = tmp[:, 0] + tmp[:, 1]
        d += tmp[:, 2]
        torch.minimum(dist, d, out=dist)
        far = dist.argmax(-1, keepdim=True)
    return out


def _fps_numpy(xyz: np.ndarray, m: int) -> np.ndarray:
    b, p, _ = xyz.shape
    out = np.empty((b, m), dtype=np.int64)
    for j in range(b):
        cols = np.ascontiguousarray(xyz[j].T)
        tmp = np.empty_like(cols)
        dist = np.full(p, np.inf, dtype=cols.dtype)
        far = 0
        for i in range(m):
            out[j, i] = far
            np.subtract(cols, cols[:, far:far + 1], out=tmp)
            np.multiply(tmp, tmp, out=tmp)
            d = tmp[0] + tmp[1]
            d += tmp[2]
            np.minimum(dist, d, out=dist)
            far = int(dist.argmax())
    return out


def _groups(c: int) -> int:
    return max(1, min(8, c // 4))


class ResBlock3d(nn.Module):
    """Pre-activation residual block of two 3x3x3 convolutions (GroupNorm: no batch coupling)."""

    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.n1 = nn.GroupNorm(_groups(cin), cin)
        self.c1 = nn.Conv3d(cin, cout, 3, padding=1)
        self.n2 = nn.GroupNorm(_groups(cout), cout)
        self.c2 = nn.Conv3d(cout, cout, 3, padding=1)
        self.skip = nn.Identity() if cin == cout else nn.Conv3d(cin, cout, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.c1(F.silu(self.n1(x)))
        h = self.c2(F.silu(self.n2(h)))
        return self.skip(x) + h


class ResUNet3d(nn.Module):
    """Dense 3-D residual U-Net: one block per level down, stride-2 convs, transposed convs up."""

    def __init__(self, cin: int, channels: tuple[int, ...]):
        super().__init__()
        self.stem = nn.Conv3d(cin, channels[0], 3, padding=1)
        self.inp = ResBlock3d(channels[0], channels[0])
        self.down = nn.ModuleList()
        self.enc = nn.ModuleList()
        for a, b in zip(channels[:-1], channels[1:], strict=True):
            self.down.append(nn.Conv3d(a, b, 2, stride=2))
            self.enc.append(ResBlock3d(b, b))
        self.up = nn.ModuleList()
        self.dec = nn.ModuleList()
        for a, b in zip(channels[:0:-1], channels[-2::-1], strict=True):
            self.up.append(nn.ConvTranspose3d(a, b, 2, stride=2))
            self.dec.append(ResBlock3d(2 * b, b))
        self.out_norm = nn.GroupNorm(_groups(channels[0]), channels[0])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[0] == 1 and x.device.type == "cpu":
            # A lone small volume falls off oneDNN onto a ~10x slower CPU conv3d kernel (measured
            # 15 ms vs 1.7 ms per conv at 32x32x4x16); a batch of two stays on oneDNN.
            return self._forward(x.expand(2, *x.shape[1:]).contiguous())[:1]
        return self._forward(x)

    def _forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.inp(self.stem(x))
        skips = [h]
        for down, enc in zip(self.down, self.enc, strict=True):
            h = enc(down(h))
            skips.append(h)
        skips.pop()
        for up, dec in zip(self.up, self.dec, strict=True):
            h = dec(torch.cat([up(h), skips.pop()], dim=1))
        return F.silu(self.out_norm(h))


@dataclass
class Context:
    """The encoded cloud, shared by every action of a state.

    tokens: (B, M, d) point tokens; token_xyz: (B, M, 3) their normalised positions;
    pooled: (B, d) global feature; kv: per denoiser block, cached cross-attention keys/values;
    points / point_feats: (B, P, 3) every input point and (B, P, local_dim) its feature, for the
    denoiser's nearest-neighbour lookup (None when the model has no local features).
    """

    tokens: torch.Tensor
    token_xyz: torch.Tensor
    pooled: torch.Tensor
    kv: list[tuple[torch.Tensor, torch.Tensor]] | None = None
    points: torch.Tensor | None = None
    point_feats: torch.Tensor | None = None

    def without_kv(self) -> Context:
        """The same encoding with no cached keys/values (for another denoiser that shares the encoder)."""
        return dataclasses.replace(self, kv=None)


class PointCloudEncoder(nn.Module):
    """Normalised cloud (B, P, 3) -> Context (voxel U-Net features on FPS tokens + Transformer)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        fdim = 3 + 6 * cfg.fourier_bands
        self.point_mlp = nn.Sequential(nn.Linear(fdim, cfg.point_dim), nn.GELU(), nn.Linear(cfg.point_dim, cfg.point_dim))
        self.unet = ResUNet3d(cfg.point_dim + 1, cfg.unet_channels)
        self.fuse = nn.Sequential(nn.Linear(cfg.point_dim + cfg.unet_channels[0], cfg.d_model), nn.GELU(),
                                  nn.Linear(cfg.d_model, cfg.d_model))
        self.pos = nn.Linear(fdim, cfg.d_model)
        self.layers = nn.ModuleList(
            nn.TransformerEncoderLayer(cfg.d_model, cfg.n_heads, cfg.ff_mult * cfg.d_model, dropout=0.0,
                                       activation="gelu", batch_first=True, norm_first=True)
            for _ in range(cfg.enc_layers)
        )
        self.norm = nn.LayerNorm(cfg.d_model)
        self.local = (nn.Sequential(nn.Linear(cfg.point_dim + cfg.unet_channels[0], cfg.local_dim), nn.GELU(),
                                    nn.Linear(cfg.local_dim, cfg.local_dim)) if cfg.local_k else None)
        self.register_buffer("grid_lo", torch.tensor(cfg.grid_lo, dtype=torch.float32), persistent=False)
        self.register_buffer("grid_hi", torch.tensor(cfg.grid_hi, dtype=torch.float32), persistent=False)

    def voxelize(self, xyz: torch.Tensor, feats: torch.Tensor) -> torch.Tensor:
        """Scatter-mean point features into the dense grid (B, C + 1, gx, gy, gz); last channel = occupancy."""
        b, p, c = feats.shape
        gx, gy, gz = self.cfg.grid
        dims = torch.tensor([gx, gy, gz], device=xyz.device)
        rel = (xyz - self.grid_lo) / (self.grid_hi - self.grid_lo)
        ijk = torch.minimum(torch.clamp((rel * dims).floor().long(), min=0), dims - 1)
        flat = (ijk[..., 0] * gy + ijk[..., 1]) * gz + ijk[..., 2]
        flat = (flat + torch.arange(b, device=xyz.device)[:, None] * (gx * gy * gz)).reshape(-1)
        ones = torch.ones(b * p, 1, device=xyz.device, dtype=feats.dtype)
        acc = torch.zeros(b * gx * gy * gz, c + 1, device=xyz.device, dtype=feats.dtype)
        acc = acc.index_add(0, flat, torch.cat([feats.reshape(-1, c), ones], dim=1))
        count = acc[:, c:]
        mean = acc[:, :c] / count.clamp(min=1.0)
        vol = torch.cat([mean, (count > 0).to(feats.dtype)], dim=1)
        return vol.reshape(b, gx, gy, gz, c + 1).permute(0, 4, 1, 2, 3)

    def gather(self, vol: torch.Tensor, xyz: torch.Tensor) -> torch.Tensor:
        """Trilinear features of the grid at the points: (B, C, gx, gy, gz), (B, P, 3) -> (B, P, C)."""
        g = 2.0 * (xyz - self.grid_lo) / (self.grid_hi - self.grid_lo) - 1.0
        # grid_sample's last axis is (W, H, D) = (z, y, x) for a volume laid out (x, y, z).
        grid = g.flip(-1)[:, None, None, :, :]
        out = F.grid_sample(vol, grid, mode="bilinear", padding_mode="border", align_corners=False)
        return out[:, :, 0, 0, :].transpose(1, 2)

    def forward(self, xyz: torch.Tensor) -> Context:
        ff = fourier(xyz, self.cfg.fourier_bands)
        pf = self.point_mlp(ff)
        vol = self.unet(self.voxelize(xyz, pf))
        # Only the token points need fused features: gather the U-Net back at those points alone.
        idx = farthest_point_indices(xyz.detach(), self.cfg.n_tokens)
        rows = torch.arange(xyz.shape[0], device=xyz.device)[:, None]
        tok_xyz = xyz[rows, idx]
        feats = self.fuse(torch.cat([pf[rows, idx], self.gather(vol, tok_xyz)], dim=-1))
        h = feats + self.pos(ff[rows, idx])
        for layer in self.layers:
            h = layer(h)
        h = self.norm(h)
        points = point_feats = None
        if self.local is not None:  # every point's feature, for the denoiser's neighbour lookup
            points = xyz
            point_feats = self.local(torch.cat([pf, self.gather(vol, xyz)], dim=-1))
        return Context(tokens=h, token_xyz=tok_xyz, pooled=h.mean(dim=1), points=points, point_feats=point_feats)


def _modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return torch.addcmul(shift, x, 1 + scale)


def _attend(q: torch.Tensor, k_t: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """softmax(q k^T) v with k pre-transposed and pre-scaled. Plain matmuls: for a handful of queries the
    CPU flash kernel costs ~0.5 ms a call, ten times the math (measured)."""
    return torch.softmax(q @ k_t, dim=-1) @ v


class DenoiserBlock(nn.Module):
    """AdaLN-zero block: self-attention inside each action, cross-attention to the cloud, MLP.

    Its nine modulation vectors (shift, scale, gate per sub-layer) come from the denoiser,
    which computes those of all blocks in one matmul.
    """

    def __init__(self, d: int, heads: int, ff_mult: int):
        super().__init__()
        self.h = heads
        self.scale = (d // heads) ** -0.5
        self.n1 = nn.LayerNorm(d, elementwise_affine=False)
        self.qkv = nn.Linear(d, 3 * d)
        self.o1 = nn.Linear(d, d)
        self.n2 = nn.LayerNorm(d, elementwise_affine=False)
        self.q2 = nn.Linear(d, d)
        self.kv2 = nn.Linear(d, 2 * d)
        self.o2 = nn.Linear(d, d)
        self.n3 = nn.LayerNorm(d, elementwise_affine=False)
        self.mlp = nn.Sequential(nn.Linear(d, ff_mult * d), nn.GELU(), nn.Linear(ff_mult * d, d))

    def _heads(self, x: torch.Tensor) -> torch.Tensor:
        *lead, n, d = x.shape
        return x.reshape(*lead, n, self.h, d // self.h).transpose(-3, -2)

    def _merge(self, x: torch.Tensor) -> torch.Tensor:
        *lead, h, n, dh = x.shape
        return x.transpose(-3, -2).reshape(*lead, n, h * dh)

    def context_kv(self, tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Scaled, transposed keys (B, H, dh, M) and values (B, H, M, dh) of the cloud tokens:
        computed once per state, reused by every denoising step and every action."""
        k, v = self.kv2(tokens).chunk(2, dim=-1)
        return (self._heads(k) * self.scale).transpose(-1, -2), self._heads(v)

    def forward(self, x: torch.Tensor, mods: list[torch.Tensor], kv: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
        """x: (B, A, 2, d) action tokens; mods: nine (B, A or 1, 1, d) tensors; kv: from ``context_kv``."""
        b, a, two, d = x.shape
        s1, sc1, g1, s2, sc2, g2, s3, sc3, g3 = mods
        # Self-attention over the two tokens of one action only: the batch axes hold (state, action).
        # Split into heads before q/k/v (one reshape): each head's slice of qkv holds its q, k and v.
        q, k, v = self._heads(self.qkv(_modulate(self.n1(x), s1, sc1))).chunk(3, dim=-1)
        att = _attend(q * self.scale, k.transpose(-1, -2), v)
        x = torch.addcmul(x, g1, self.o1(self._merge(att)))
        # Cross-attention: each query attends to the cloud tokens alone (softmax over keys only).
        q = self._heads(self.q2(_modulate(self.n2(x), s2, sc2)).reshape(b, a * two, d))
        att = _attend(q, kv[0], kv[1])
        x = torch.addcmul(x, g2, self.o2(self._merge(att)).reshape(b, a, two, d))
        return torch.addcmul(x, g3, self.mlp(_modulate(self.n3(x), s3, sc3)))


class LocalGeometry(nn.Module):
    """What the cloud looks like right where an action point is now: the ``local_k`` nearest input points,
    their features and exact offsets, pooled into one vector per action token.

    Computed from the noisy point at every denoising step, so as the sample settles the lookup
    sharpens onto the object's surface; pooled tokens of a coarse grid alone leave a sample
    several centimetres off (measured, docs/decisions/0041-local-geometry.md).
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.k = cfg.local_k
        self.scale = cfg.local_scale
        self.bands = cfg.fourier_bands
        fdim = 3 + 6 * cfg.fourier_bands
        self.inp = nn.Linear(cfg.local_dim + fdim + 1, cfg.d_model)
        self.mlp = nn.Sequential(nn.GELU(), nn.Linear(cfg.d_model, cfg.d_model), nn.GELU(),
                                 nn.Linear(cfg.d_model, cfg.d_model))
        self.out = nn.Linear(cfg.d_model, cfg.d_model)

    def forward(self, ctx: Context, x: torch.Tensor) -> torch.Tensor:
        """x: (B, A, 2, 3) noisy action points -> (B, A, 2, d) local features."""
        if ctx.points is None or ctx.point_feats is None:
            raise ValueError("this model looks up local geometry: the context needs points and point_feats")
        b, a, two, _ = x.shape
        pts, feats = ctx.points, ctx.point_feats
        p = pts.shape[1]
        q = x.reshape(b, a * two, 3)
        d2 = (q.square().sum(-1, keepdim=True) - 2.0 * q @ pts.transpose(1, 2)
              + pts.square().sum(-1)[:, None, :])
        idx = d2.topk(min(self.k, p), dim=-1, largest=False).indices  # (B, Q, k)
        flat = (idx + torch.arange(b, device=x.device)[:, None, None] * p).reshape(-1)
        nb_xyz = pts.reshape(b * p, 3)[flat].reshape(*idx.shape, 3)
        nb_f = feats.reshape(b * p, -1)[flat].reshape(*idx.shape, -1)
        off = (nb_xyz - q[:, :, None, :]) * self.scale
        dist = off.norm(dim=-1, keepdim=True)
        h = self.mlp(self.inp(torch.cat([nb_f, fourier(off, self.bands), dist], dim=-1)))
        return self.out(h.max(dim=2).values).reshape(b, a, two, -1)


class ActionDenoiser(nn.Module):
    """Predicts the noise of A actions per state: (B, A, 2, 3) noisy points, (B, A) timesteps -> (B, A, 2, 3).

    Timesteps may also be (B, 1) when every action of a state shares one (sampling): the
    conditioning is then computed once per state and broadcast.
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        d = cfg.d_model
        self.cfg = cfg
        self.inp = nn.Linear(3 + 6 * cfg.fourier_bands, d)
        self.role = nn.Parameter(torch.randn(2, d) * 0.02)
        self.t_mlp = nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, d))
        self.pool_proj = nn.Linear(d, d)
        self.centre_proj = nn.Linear(2, d) if cfg.condition_on_centre else None
        self.world_inp = nn.Linear(3 + 6 * cfg.fourier_bands, d) if cfg.world_xy else None
        self.blocks = nn.ModuleList(DenoiserBlock(d, cfg.n_heads, cfg.ff_mult) for _ in range(cfg.dec_layers))
        self.local = LocalGeometry(cfg) if cfg.local_k else None
        if cfg.self_condition:  # the previous clean-action estimate, and whether there is one
            self.sc_inp = nn.Linear(3 + 6 * cfg.fourier_bands, d)
            self.sc_flag = nn.Parameter(torch.zeros(d))
        # AdaLN-zero: modulations of every block plus the output layer's, all zero at the start.
        self.ada = nn.Linear(d, (9 * cfg.dec_layers + 2) * d)
        self.out_norm = nn.LayerNorm(d, elementwise_affine=False)
        self.out = nn.Linear(d, 3)
        for m in (self.ada, self.out):
            nn.init.zeros_(m.weight)
            nn.init.zeros_(m.bias)
        # x0-prediction converts to ε with the schedule's cumulative alphas (set by the policy object;
        # the default schedule until then). Not saved: the diffusion config is.
        from policy.config import DiffusionConfig
        from policy.diffusion import Diffusion

        self.register_buffer("alphas_cumprod", Diffusion(DiffusionConfig()).alphas_cumprod("cpu").float(),
                             persistent=False)

    def set_schedule(self, alphas_cumprod: torch.Tensor) -> None:
        self.alphas_cumprod = alphas_cumprod.detach().to(self.alphas_cumprod.device, torch.float32).clone()

    def error_weight(self, t: torch.Tensor) -> torch.Tensor:
        """Per-timestep factor that turns an ε-MSE into this model's own training loss: 1 for an
        ε-predicting model, (1 − ᾱ_t) / ᾱ_t (= the x0-MSE) for an x0-predicting one. Diffusion-DPO and the
        implicit reward compare models on the loss they were trained with; in ε units an x0 model's
        errors near t = 0 are multiplied by up to ~10^4 and would drown every other draw."""
        if self.cfg.prediction == "epsilon":
            return torch.ones_like(t, dtype=torch.float32)
        a = self.alphas_cumprod[t]
        return (1.0 - a) / a

    def prepare(self, ctx: Context) -> Context:
        """Cache the cross-attention keys/values of every block (idempotent)."""
        if ctx.kv is None:
            ctx.kv = [blk.context_kv(ctx.tokens) for blk in self.blocks]
        return ctx

    def forward(self, ctx: Context, x: torch.Tensor, t: torch.Tensor, centre: torch.Tensor | None = None,
                x0_prev: torch.Tensor | None = None) -> torch.Tensor:
        """Predicted noise (B, A, 2, 3), whatever the output layer predicts."""
        return self.predict(ctx, x, t, centre, x0_prev)[0]

    def predict(self, ctx: Context, x: torch.Tensor, t: torch.Tensor, centre: torch.Tensor | None = None,
                x0_prev: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(ε, x0): the noise prediction and the clean-action prediction it implies (the raw output of an
        x0-predicting model). ``x0_prev``: a self-conditioning model's previous estimate (None: none yet)."""
        out = self._raw(ctx, x, t, centre, x0_prev)
        a = self.alphas_cumprod[t][..., None, None]  # t (B, A) or (B, 1) -> (B, A|1, 1, 1)
        if self.cfg.prediction == "epsilon":
            return out, (x - (1.0 - a).sqrt() * out) / a.sqrt()
        eps = (x - a.sqrt() * out) / (1.0 - a).sqrt()
        return eps, out

    def _raw(self, ctx: Context, x: torch.Tensor, t: torch.Tensor, centre: torch.Tensor | None = None,
             x0_prev: torch.Tensor | None = None) -> torch.Tensor:
        self.prepare(ctx)
        h = self.inp(fourier(x, self.cfg.fourier_bands)) + self.role
        where = x
        if self.cfg.self_condition and x0_prev is not None:
            x0_prev = x0_prev.detach().expand_as(x)
            h = h + self.sc_inp(fourier(x0_prev, self.cfg.fourier_bands)) + self.sc_flag
            where = x0_prev
        if self.local is not None:
            h = h + self.local(ctx, where)
        if self.world_inp is not None:  # the token's table-frame position (decision 0092)
            if centre is None:
                raise ValueError("this model places actions in the table's frame: pass centre (B, 2)")
            h = h + self.world_inp(fourier(table_frame(where, centre), self.cfg.fourier_bands))
        c = self.t_mlp(timestep_embedding(t, self.cfg.d_model)) + self.pool_proj(ctx.pooled)[:, None, :]
        if self.centre_proj is not None:
            if centre is None:
                raise ValueError("this model conditions on the cloud centre: pass centre (B, 2)")
            c = c + self.centre_proj(centre)[:, None, :]
        mods = self.ada(F.silu(c))[:, :, None, :].chunk(9 * len(self.blocks) + 2, dim=-1)
        for i, (blk, kv) in enumerate(zip(self.blocks, ctx.kv, strict=True)):
            h = blk(h, mods[9 * i:9 * i + 9], kv)
        return self.out(_modulate(self.out_norm(h), mods[-2], mods[-1]))


class PolicyNet(nn.Module):
    """Encoder + denoiser; ``forward`` is the training call (one encoder pass per state)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.encoder = PointCloudEncoder(cfg)
        self.denoiser = ActionDenoiser(cfg)

    def encode(self, xyz: torch.Tensor) -> Context:
        return self.denoiser.prepare(self.encoder(xyz))

    def forward(self, xyz: torch.Tensor, x: torch.Tensor, t: torch.Tensor, centre: torch.Tensor | None = None,
                self_condition: bool = False) -> torch.Tensor:
        """xyz (B, P, 3) normalised clouds; x (B, A, 2, 3) noisy actions; t (B, A) timesteps -> noise (B, A, 2, 3).
        ``self_condition``: first estimate x0 without gradient and condition on it (training half the time)."""
        return self.predict(xyz, x, t, centre, self_condition)[0]

    def predict(self, xyz: torch.Tensor, x: torch.Tensor, t: torch.Tensor, centre: torch.Tensor | None = None,
                self_condition: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """(ε, x0) as ``ActionDenoiser.predict``, one encoder pass; the training call."""
        ctx = self.encode(xyz)
        x0_prev = None
        if self_condition and self.cfg.self_condition:
            with torch.no_grad():
                x0_prev = self.denoiser.predict(ctx, x, t, centre)[1]
        return self.denoiser.predict(ctx, x, t, centre, x0_prev)

    def set_schedule(self, alphas_cumprod: torch.Tensor) -> None:
        self.denoiser.set_schedule(alphas_cumprod)
