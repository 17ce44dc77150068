"""LeWM backbone: ViT encoder that keeps patch tokens, CLS projector, AdaLN-zero predictor.

Follows LeWM (Maes et al.): a ViT-Tiny encoder (192-d), a BatchNorm MLP
projector on the CLS token, and a causal transformer predictor conditioned on
actions through zero-initialised AdaLN. The predictor's unit step is one action
segment (``ModelConfig.segment_len`` control steps).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import nn

from .config import BackboneConfig
from .layers import MLP, AdaLNZeroBlock, Block

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def to_float_images(images: torch.Tensor) -> torch.Tensor:
    """uint8 in [0, 255] or float in [0, 1] -> float32 in [0, 1], same shape."""
    if images.dtype == torch.uint8:
        return images.float() / 255.0
    return images.float()


class ViTEncoder(nn.Module):
    """ViT over single images: (B, 3, H, W) in [0, 1] -> (B, 1 + P, D) (CLS first)."""

    def __init__(self, cfg: BackboneConfig):
        super().__init__()
        d = cfg.embed_dim
        self.image_size = cfg.image_size
        self.grid = cfg.image_size // cfg.patch_size
        self.patch_embed = nn.Conv2d(3, d, kernel_size=cfg.patch_size, stride=cfg.patch_size)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, d))
        self.pos_embed = nn.Parameter(torch.randn(1, 1 + self.grid**2, d) * 0.02)
        self.blocks = nn.ModuleList(
            [Block(d, cfg.encoder_heads, cfg.encoder_mlp_ratio) for _ in range(cfg.encoder_depth)]
        )
        self.norm = nn.LayerNorm(d)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        if pixels.shape[-1] != self.image_size or pixels.shape[-2] != self.image_size:
            pixels = F.interpolate(pixels, size=(self.image_size, self.image_size), mode="bilinear", align_corners=False)
        pixels = pixels.to(self.patch_embed.weight.dtype)
        x = self.patch_embed((pixels - self.mean.to(pixels.dtype)) / self.std.to(pixels.dtype))
        x = rearrange(x, "b d h w -> b (h w) d")
        x = torch.cat([self.cls_token.expand(x.shape[0], -1, -1), x], dim=1) + self.pos_embed
        for blk in self.blocks:
            x = blk(x)
        return self.norm(x)


class CLSProjector(nn.Module):
    """LeWM projector on the per-view CLS tokens: (N, V, D) -> (N, D), BatchNorm MLP."""

    def __init__(self, cfg: BackboneConfig):
        super().__init__()
        d = cfg.embed_dim
        self.mlp = MLP(cfg.num_views * d, cfg.projector_hidden, d, norm=nn.BatchNorm1d(cfg.projector_hidden))

    def forward(self, cls: torch.Tensor) -> torch.Tensor:
        return self.mlp(rearrange(cls, "n v d -> n (v d)"))


class SegmentActionEmbedder(nn.Module):
    """LeWM action embedder for the predictor: (B, S, segment_len, A) -> (B, S, D)."""

    def __init__(self, segment_len: int, action_dim: int, dim: int):
        super().__init__()
        self.mlp = MLP(segment_len * action_dim, 4 * dim, dim)

    def forward(self, segments: torch.Tensor) -> torch.Tensor:
        return self.mlp(rearrange(segments, "b s l a -> b s (l a)"))


class LeWMPredictor(nn.Module):
    """Causal transformer predictor with AdaLN-zero action conditioning.

    latents: (B, T, D), action embeddings: (B, T, D) (action taken after frame t)
    -> predicted next latents (B, T, D).
    """

    def __init__(self, cfg: BackboneConfig):
        super().__init__()
        d = cfg.embed_dim
        self.pos_embed = nn.Parameter(torch.randn(1, cfg.max_frames, d) * 0.02)
        self.blocks = nn.ModuleList(
            [
                AdaLNZeroBlock(
                    d, cfg.predictor_heads, cfg.predictor_mlp_dim, d, dim_head=cfg.predictor_dim_head, dropout=cfg.dropout
                )
                for _ in range(cfg.predictor_depth)
            ]
        )
        self.norm = nn.LayerNorm(d)
        self.pred_proj = MLP(d, cfg.projector_hidden, d, norm=nn.BatchNorm1d(cfg.projector_hidden))

    def forward(self, latents: torch.Tensor, act_emb: torch.Tensor) -> torch.Tensor:
        t = latents.shape[1]
        x = latents + self.pos_embed[:, :t]
        for blk in self.blocks:
            x = blk(x, act_emb, causal=True)
        x = self.norm(x)
        b = x.shape[0]
        return rearrange(self.pred_proj(rearrange(x, "b t d -> (b t) d")), "(b t) d -> b t d", b=b)

    def rollout(self, history: torch.Tensor, history_act: torch.Tensor, future_act: torch.Tensor) -> torch.Tensor:
        """Autoregressive prediction over J segments.

        history: (B, T, D) latents; history_act: (B, T'-1, D) embeddings of the segments
        between history frames (T' >= T; the last T-1 are used); future_act: (B, J, D).
        Returns (B, J, D). The context grows with the predictions (history + predicted
        latents, at most ``max_frames``), exactly the causal context the predictor is
        trained on in the teacher-forced window of ``WorldModel.forward``; LeWM truncates
        to its training history instead, which is the same rule for its training window.
        """
        t_hist = history.shape[1]
        lat, preds = history, []
        acts = history_act[:, history_act.shape[1] - (t_hist - 1) :] if t_hist > 1 else history_act[:, :0]
        max_frames = self.pos_embed.shape[1]
        for j in range(future_act.shape[1]):
            acts = torch.cat([acts, future_act[:, j : j + 1]], dim=1)
            nxt = self(lat[:, -max_frames:], acts[:, -max_frames:])[:, -1:]
            preds.append(nxt)
            lat = torch.cat([lat, nxt], dim=1)
        return torch.cat(preds, dim=1)


@dataclass
class BackboneOutput:
    patch_tokens: torch.Tensor  # (B, T, V, P, D)
    cls: torch.Tensor  # (B, T, V, D)
    latent: torch.Tensor  # (B, T, D) projected LeWM frame latent


class LeWMBackbone(nn.Module):
    """Encoder + projector + predictor. ``encode`` keeps the patch tokens."""

    def __init__(self, cfg: BackboneConfig, segment_len: int, action_dim: int):
        super().__init__()
        self.cfg = cfg
        self.encoder = ViTEncoder(cfg)
        self.projector = CLSProjector(cfg)
        self.action_embedder = SegmentActionEmbedder(segment_len, action_dim, cfg.embed_dim)
        self.predictor = LeWMPredictor(cfg)

    def encode(self, images: torch.Tensor) -> BackboneOutput:
        """images: (B, T, V, 3, H, W) uint8 or float in [0, 1]."""
        b, t, v = images.shape[:3]
        tokens = self.encoder(to_float_images(rearrange(images, "b t v c h w -> (b t v) c h w")))
        cls = rearrange(tokens[:, 0], "(b t v) d -> (b t) v d", b=b, t=t, v=v)
        latent = rearrange(self.projector(cls), "(b t) d -> b t d", b=b)
        return BackboneOutput(
            patch_tokens=rearrange(tokens[:, 1:], "(b t v) p d -> b t v p d", b=b, t=t, v=v),
            cls=rearrange(cls, "(b t) v d -> b t v d", b=b),
            latent=latent,
        )
