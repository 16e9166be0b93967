"""The E3Flow network: observation encoder (points + image + proprioception) and the spherical U-Net.

    net = E3FlowNetwork(NetworkConfig.preset("paper"))
    cond = net.encode(point_cloud, image, eef_pos, eef_rot, gripper, center)   # once per action chunk
    prepared = net.prepare(cond)                                                # once per action chunk
    v = net.denoise(x, t, prepared=prepared)                                    # every flow / diffusion step

Shapes (To = n_obs_steps, T = horizon, n = (lmax+1)^2): point_cloud (B, To, N, 3|6), image (B, To, 3, H, W) in
[-1, 1] or None, eef_pos (B, To, 3), eef_rot (B, To, 3, 3), gripper (B, To, 2), center (B, 3); cond
(B, n, C_cond); x and v (B, T, n, 3) irreps actions (see proprio.action_to_irreps). Rotating every position,
rotation and x by g (about ``center``) turns cond and v by the Wigner-D of g; translating positions and center
together changes nothing.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from e3flow.errors import DictConfig
from e3flow.model.fusion import FUSION_MODES, Fusion
from e3flow.model.image_encoder import ResNet18
from e3flow.model.point_encoder import PointCloudEncoder
from e3flow.model.proprio import ACTION_CHANNELS, PROPRIO_CHANNELS, proprio_to_irreps
from e3flow.model.unet import UNET_NORMS, SphericalTemporalUNet

#: NetworkConfig.preset(name): overrides of the defaults
PRESETS = {
    "paper": {},  # the predecessor's sizes
    # cpu: per-op overhead, not arithmetic, bounds small layers on 2 cores, so fewer points in the
    # first (most numerous) level and two U-Net levels instead of three (RF-10 0.28 s -> 0.14 s).
    "cpu": dict(encoder_channels=(8, 16, 16, 32, 32), encoder_points=(256, 128, 64, 32, 16),
                visual_dim=32, radial_basis=32, image_width=16, image_dim=32, unet_down_dims=(32, 64), time_dim=32),
}


@dataclass
class NetworkConfig(DictConfig):
    """Sizes of the E3Flow network. Variants (fusion, widths) are values here, never code copies."""

    lmax: int = 2
    """Highest spherical-harmonic degree of every feature."""
    n_obs_steps: int = 2
    """Observation steps To encoded into the condition."""
    encoder_channels: tuple[int, ...] = (16, 32, 64, 128, 256)
    """Irreps channels of the five graph-attention levels."""
    encoder_points: tuple[int, ...] = (1024, 512, 256, 128, 64)
    """Points kept at each level (farthest point sampling)."""
    visual_dim: int = 128
    """Irreps channels of the pooled point feature (the paper's 128-dim visual feature)."""
    knn_k: int = 16
    """Neighbours per point in the graph."""
    attention_heads: int = 4
    radial_basis: int = 128
    """Gaussian functions of edge length."""
    radial_cutoff: float = 2.0
    """Largest edge length the radial basis resolves, in normalised units."""
    image_width: int = 64
    """First-stage width of the ResNet-18 (64 is the standard network)."""
    image_dim: int = 128
    """Width of the image tokens and pooled vector."""
    fusion: str = "fem"
    """How the eye-in-hand image enters: 'fem' (cross-attention + gate), 'cat' (concatenation), 'none'."""
    unet_down_dims: tuple[int, ...] = (200, 400, 800)
    """Irreps channels of the U-Net levels."""
    unet_norm: str = "sequence"
    """The U-Net's norms (unet.UNET_NORMS): "sequence" takes statistics over the whole action sequence (time and
    channel groups), so the predicted velocity scales with its input; "step" normalises each time step alone."""
    unet_kernel: int = 5
    """Temporal kernel size."""
    time_dim: int = 128
    """Width of the time embedding."""
    n_times: int = 1
    """Time inputs of the denoiser: 1 (flow / diffusion), 2 (MeanFlow-style (r, t))."""

    def __post_init__(self):
        self.encoder_channels = tuple(self.encoder_channels)
        self.encoder_points = tuple(self.encoder_points)
        self.unet_down_dims = tuple(self.unet_down_dims)
        if self.fusion not in FUSION_MODES:
            raise ValueError(f"NetworkConfig.fusion must be one of {FUSION_MODES}, got {self.fusion!r}")
        if self.unet_norm not in UNET_NORMS:
            raise ValueError(f"NetworkConfig.unet_norm must be one of {UNET_NORMS}, got {self.unet_norm!r}")
        if len(self.encoder_channels) != len(self.encoder_points):
            raise ValueError("NetworkConfig.encoder_channels and encoder_points need one entry per level")
        if self.lmax < 1:
            raise ValueError("NetworkConfig.lmax must be >= 1: positions and rotations are l=1 features")

    @classmethod
    def preset(cls, name: str, **overrides) -> "NetworkConfig":
        """'paper': the predecessor's sizes; 'cpu': small enough for tests and training on 2 CPU cores."""
        if name not in PRESETS:
            raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
        return cls(**{**PRESETS[name], **overrides})


class E3FlowNetwork(nn.Module):
    def __init__(self, cfg: NetworkConfig):
        super().__init__()
        self.cfg = cfg
        self.points = PointCloudEncoder(cfg.lmax, cfg.encoder_channels, cfg.encoder_points, cfg.visual_dim,
                                        cfg.knn_k, cfg.attention_heads, cfg.radial_basis, cfg.radial_cutoff)
        self.fusion = Fusion(cfg.fusion, cfg.visual_dim, cfg.image_dim, cfg.attention_heads)
        self.image = ResNet18(cfg.image_dim, cfg.image_width) if self.fusion.uses_image else None
        self.cond_channels = cfg.n_obs_steps * (cfg.visual_dim + PROPRIO_CHANNELS)
        self.unet = SphericalTemporalUNet(cfg.lmax, ACTION_CHANNELS, self.cond_channels, cfg.unet_down_dims,
                                          cfg.unet_kernel, cfg.time_dim, cfg.n_times, norm=cfg.unet_norm)

    def encode(self, point_cloud, image, eef_pos, eef_rot, gripper, center, point_graph=None) -> torch.Tensor:
        """Observation -> global irreps condition (B, n, n_obs_steps * (visual_dim + 4)). See module docstring.

        point_graph (B, To, G) or None: the first encoder level's graph of each cloud (PointCloudEncoder.forward).
        """
        B, To = point_cloud.shape[:2]
        if To != self.cfg.n_obs_steps:
            raise ValueError(f"expected {self.cfg.n_obs_steps} observation steps, got {To}")
        flat_center = center.repeat_interleave(To, dim=0)
        graph = None if point_graph is None else point_graph.flatten(0, 1)
        f = self.points(point_cloud.flatten(0, 1), flat_center, graph)  # (B*To, n, C)
        tokens = pooled = None
        if self.image is not None:
            if image is None:
                raise ValueError(f"fusion {self.cfg.fusion!r} needs the eye-in-hand image")
            tokens, pooled = self.image(image.flatten(0, 1))
        f = self.fusion(f, tokens, pooled).unflatten(0, (B, To))
        proprio = proprio_to_irreps(eef_pos - center.unsqueeze(1), eef_rot, gripper, self.cfg.lmax)
        cond = torch.cat([f, proprio], dim=-1)  # (B, To, n, C + 4)
        return cond.transpose(1, 2).flatten(2)

    def prepare(self, cond: torch.Tensor) -> list[torch.Tensor]:
        """The condition's FiLM modulations for every U-Net block: computed once per chunk, reused each step."""
        return self.unet.prepare(cond)

    def denoise(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor | None = None,
                prepared: list[torch.Tensor] | None = None) -> torch.Tensor:
        """x (B, T, n, 3), t (B, n_times) in [0, 1], cond (B, n, C_cond) or prepare(cond) -> (B, T, n, 3)."""
        return self.unet(x, t, cond, prepared)
