"""The paper's non-equivariant baselines behind E3FlowNetwork's three calls: DP (Chi et al.) and DP3 (Ze et al.).

    net = make_network(NetworkConfig.preset("cpu", architecture="dp3"))        # e3flow/model/network.py
    cond = net.encode(point_cloud, image, eef_pos, eef_rot, gripper, center)   # once per action chunk
    prepared = net.prepare(cond)                                                # once per action chunk
    y = net.predict(x, t, prepared)                                             # every denoising step

Inputs are the policy's normalised, gripper-centred ones (Normalizer.observation): point_cloud (B, To, N, 3|6),
image (B, To, 3, H, W) in [-1, 1] (the wrist camera), eef_pos (B, To, 3), eef_rot (B, To, 3, 3), gripper (B, To, 2),
center (B, 3) (zeros: the cloud is already centred on the latest eef), base_pos (B, 3) the robot base relative to
it (read when NetworkConfig.base_position: with it the state says where the gripper is in the base frame, as the
world-frame state of DP's and DP3's papers does), head_image (B, To, 3, H', W') in [-1, 1] (DP only). cond
(B, C_cond); x and y (B, T, 10) normalised actions (y: the method's velocity or noise).

Both feed the same :class:`~e3flow.model.cnn_unet.ConditionalUnet1D` with the observation features of every
step concatenated (DP's ``obs_as_global_cond``). Neither is equivariant: a rotated scene is a new input.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch import nn

from contract.actions import ACTION_DIM
from e3flow.model.cnn_unet import ConditionalUnet1D
from e3flow.model.image_encoder import ResNet18

if TYPE_CHECKING:  # network.py imports this module
    from e3flow.model.network import NetworkConfig

#: proprioception per step: eef position (3), rotation columns 1 and 2 (6, the actions' own rotation form), gripper
#: (2), and with NetworkConfig.base_position the robot base's position relative to the latest eef (3)
PROPRIO_DIM = 11


def proprio_dim(cfg: "NetworkConfig") -> int:
    """Width of proprio_vector for this config."""
    return PROPRIO_DIM + 3 * cfg.base_position


def proprio_vector(cfg: "NetworkConfig", eef_pos: torch.Tensor, eef_rot: torch.Tensor, gripper: torch.Tensor,
                   base_pos: torch.Tensor | None) -> torch.Tensor:
    """eef_pos (B, To, 3), eef_rot (B, To, 3, 3), gripper (B, To, 2), base_pos (B, 3) -> (B, To, proprio_dim)."""
    parts = [eef_pos, eef_rot[..., :, 0], eef_rot[..., :, 1], gripper]
    if cfg.base_position:
        if base_pos is None:
            raise ValueError("NetworkConfig.base_position needs base_pos, the robot base's position (B, 3)")
        parts.append(base_pos[:, None].expand_as(eef_pos))
    return torch.cat(parts, dim=-1)


class SpatialSoftmax(nn.Module):
    """Feature map (B, C, h, w) -> keypoints (B, 2K): a 1x1 conv to K maps, softmax over the pixels, the expected
    (x, y) in [-1, 1] of each (robomimic's SpatialSoftmax, the pooling of DP's image encoder)."""

    def __init__(self, channels: int, keypoints: int):
        super().__init__()
        self.conv = nn.Conv2d(channels, keypoints, 1)

    def forward(self, f: torch.Tensor) -> torch.Tensor:
        h, w = f.shape[-2:]
        attn = self.conv(f).flatten(2).softmax(-1)  # (B, K, h*w)
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, h, device=f.device, dtype=f.dtype),
                                torch.linspace(-1, 1, w, device=f.device, dtype=f.dtype), indexing="ij")
        grid = torch.stack([xs.flatten(), ys.flatten()], -1)  # (h*w, 2)
        return (attn @ grid).flatten(1)


class ImageEncoder(nn.Module):
    """DP's per-camera encoder: ResNet-18 trunk (GroupNorm, from scratch) -> SpatialSoftmax -> Linear.

    Image (B, 3, H, W) in [-1, 1] -> (B, dim). DP replaces the ResNet's BatchNorm with GroupNorm and its global
    average pool with a spatial softmax; e3flow/model/image_encoder.py's ResNet18 already has GroupNorm.
    """

    def __init__(self, width: int, keypoints: int, dim: int):
        super().__init__()
        self.trunk = ResNet18(width=width, heads=False)
        self.pool = SpatialSoftmax(8 * width, keypoints)
        self.out = nn.Linear(2 * keypoints, dim)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.out(self.pool(self.trunk.features(image)))


class _Baseline(nn.Module):
    """What DP and DP3 share: the condition over To steps, the CNN U-Net, prepare and predict. Each sets ``image``,
    its wrist-image encoder or None (the policy requires the wrist image where it is not None)."""

    def _unet(self, cfg: "NetworkConfig", step_dim: int) -> None:
        self.cond_channels = cfg.n_obs_steps * step_dim
        self.unet = ConditionalUnet1D(ACTION_DIM, self.cond_channels, cfg.unet_down_dims, cfg.unet_kernel,
                                      cfg.time_dim, cfg.n_times)

    def _check_steps(self, x: torch.Tensor) -> None:
        if x.shape[1] != self.cfg.n_obs_steps:
            raise ValueError(f"expected {self.cfg.n_obs_steps} observation steps, got {x.shape[1]}")

    def prepare(self, cond: torch.Tensor) -> list[torch.Tensor]:
        """The condition's FiLM terms of every U-Net block: once per chunk, reused at every denoising step."""
        return self.unet.prepare(cond)

    def predict(self, x: torch.Tensor, t: torch.Tensor, prepared: list[torch.Tensor]) -> torch.Tensor:
        """x (B, T, 10) normalised actions, t (B, n_times) in [0, 1], prepared = prepare(cond) -> (B, T, 10)."""
        return self.unet(x, t, prepared=prepared)


class DPNetwork(_Baseline):
    """Diffusion Policy's image network: a ResNet-18 encoder per camera (wrist, and head when cfg.head_image),
    proprioception, all To steps concatenated -> cond (B, To * (cameras * image_dim + proprio_dim)) -> CNN U-Net."""

    def __init__(self, cfg: "NetworkConfig"):
        super().__init__()
        self.cfg = cfg
        self.image = ImageEncoder(cfg.image_width, cfg.spatial_keypoints, cfg.image_dim)
        # DP gives every camera its own encoder (share_rgb_model = False)
        self.head = ImageEncoder(cfg.image_width, cfg.spatial_keypoints, cfg.image_dim) if cfg.head_image else None
        self._unet(cfg, (2 if cfg.head_image else 1) * cfg.image_dim + proprio_dim(cfg))

    def encode(self, point_cloud, image, eef_pos, eef_rot, gripper, center, point_graph=None, head_image=None,
               base_pos=None, **extra) -> torch.Tensor:
        """-> (B, To * (cameras * image_dim + proprio_dim)); the point cloud is not used (the module docstring)."""
        self._check_steps(eef_pos)
        if image is None:
            raise ValueError("the DP network needs the eye-in-hand image 'robot0_eye_in_hand_image'")
        B, To = eef_pos.shape[:2]
        parts = [self.image(image.flatten(0, 1)).unflatten(0, (B, To))]
        if self.head is not None:
            if head_image is None:
                raise ValueError("the DP network with NetworkConfig.head_image = True needs the observation 'head_image'")
            parts.append(self.head(head_image.flatten(0, 1)).unflatten(0, (B, To)))
        parts.append(proprio_vector(self.cfg, eef_pos, eef_rot, gripper, base_pos))
        return torch.cat(parts, -1).flatten(1)


class PointNetEncoder(nn.Module):
    """DP3's compact encoder: per-point MLP c_in -> 64 -> 128 -> 256 (Linear, LayerNorm, ReLU), max over the
    points, Linear + LayerNorm to ``dim``. Cloud (B, N, c_in) -> (B, dim)."""

    def __init__(self, c_in: int, widths=(64, 128, 256), dim: int = 64):
        super().__init__()
        layers, c = [], c_in
        for w in widths:
            layers += [nn.Linear(c, w), nn.LayerNorm(w), nn.ReLU()]
            c = w
        self.mlp = nn.Sequential(*layers)
        self.project = nn.Sequential(nn.Linear(c, dim), nn.LayerNorm(dim))

    def forward(self, cloud: torch.Tensor) -> torch.Tensor:
        return self.project(self.mlp(cloud).amax(dim=1))


class DP3Network(_Baseline):
    """3D Diffusion Policy: PointNetEncoder of the centred cloud (xyz, or xyz + colour when cfg.point_colour) and a
    state MLP proprio_dim -> state_dim -> state_dim per step, concatenated over To -> cond (B, To * (point_dim +
    state_dim)) -> CNN U-Net. The wrist image is not read (``image`` is None)."""

    def __init__(self, cfg: "NetworkConfig"):
        super().__init__()
        self.cfg = cfg
        self.image = None
        self.points = PointNetEncoder(6 if cfg.point_colour else 3, cfg.point_mlp, cfg.point_dim)
        self.state = nn.Sequential(nn.Linear(proprio_dim(cfg), cfg.state_dim), nn.ReLU(),
                                   nn.Linear(cfg.state_dim, cfg.state_dim))
        self._unet(cfg, cfg.point_dim + cfg.state_dim)

    def encode(self, point_cloud, image, eef_pos, eef_rot, gripper, center, point_graph=None, base_pos=None,
               **extra) -> torch.Tensor:
        """-> (B, To * (point_dim + state_dim)); positions relative to ``center`` (zeros from the policy)."""
        self._check_steps(point_cloud)
        if self.cfg.point_colour and point_cloud.shape[-1] != 6:
            raise ValueError("NetworkConfig.point_colour = True needs a coloured cloud (B, To, N, 6)")
        B, To = point_cloud.shape[:2]
        xyz = point_cloud[..., :3] - center[:, None, None]
        cloud = torch.cat([xyz, point_cloud[..., 3:6]], -1) if self.cfg.point_colour else xyz
        f = self.points(cloud.flatten(0, 1)).unflatten(0, (B, To))
        state = self.state(proprio_vector(self.cfg, eef_pos, eef_rot, gripper, base_pos))
        return torch.cat([f, state], -1).flatten(1)
