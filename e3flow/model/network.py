"""The E3Flow network: observation encoder (points + image + proprioception) and the spherical U-Net.

    net = E3FlowNetwork(NetworkConfig.preset("paper"))
    cond = net.encode(point_cloud, image, eef_pos, eef_rot, gripper, center, base_pos=base)  # once per chunk
    prepared = net.prepare(cond)                # once per action chunk
    v = net.denoise(x, t, prepared=prepared)    # every flow / diffusion step
    v10 = net.predict(x10, t, prepared)         # the same on (B, T, 10) actions

``make_network(cfg)`` builds the network ``cfg.architecture`` names: this one ("e3flow") or a baseline ("dp",
"dp3", model/baselines.py). All three offer encode / prepare / predict, the calls E3FlowPolicy makes, and
``.image`` (the wrist-image encoder, None where the network does not read the wrist image).

Shapes (To = n_obs_steps, T = horizon, n = (lmax+1)^2): point_cloud (B, To, N, 3|6), image (B, To, 3, H, W) in
[-1, 1] or None, eef_pos (B, To, 3), eef_rot (B, To, 3, 3), gripper (B, To, 2), center (B, 3), base_pos (B, 3)
(the robot base's position); cond (B, n, C_cond); x and v (B, T, n, 3) irreps actions (see
proprio.action_to_irreps). Rotating every position (base_pos too), rotation and x by g (about ``center``) turns
cond and v by the Wigner-D of g; translating positions and center together changes nothing.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from e3flow.errors import DictConfig
from e3flow.model.baselines import DP3Network, DPNetwork
from e3flow.model.fusion import FUSION_MODES, Fusion, WristVectors
from e3flow.model.image_encoder import ResNet18
from e3flow.model.point_encoder import PointCloudEncoder
from e3flow.model.proprio import ACTION_CHANNELS, PROPRIO_CHANNELS, action_to_irreps, irreps_to_action, proprio_to_irreps
from e3flow.model.unet import UNET_NORMS, SphericalTemporalUNet

#: NetworkConfig.preset(name): overrides of the defaults
PRESETS = {
    "paper": {},  # the predecessor's sizes
    # cpu: per-op overhead, not arithmetic, bounds small layers on 2 cores, so fewer points in the
    # first (most numerous) level and two U-Net levels instead of three (RF-10 0.28 s -> 0.14 s).
    # 8 landmarks: StackBlocks 6/50 -> 25/50 at half the steps (docs/results.md, 2026-12-21); the paper preset
    # keeps the paper's encoder.
    "cpu": dict(encoder_channels=(8, 16, 16, 32, 32), encoder_points=(256, 128, 64, 32, 16),
                visual_dim=32, radial_basis=32, image_width=16, image_dim=32, unet_down_dims=(32, 64), time_dim=32,
                landmarks=8),
}
#: the networks NetworkConfig.architecture names
ARCHITECTURES = ("e3flow", "dp", "dp3")
#: DP (Chi et al.), sizes of its image configuration: ResNet-18 (width 64) per camera, 32 spatial-softmax keypoints
#: -> 64 features, ConditionalUnet1D (256, 512, 1024), kernel 5, diffusion-step embedding 128. cpu: matched to
#: E3Flow's cpu preset (encoder 0.99 M, U-Net 1.29 M): measured with OMP_NUM_THREADS=1, see docs/policy.md
DP_PRESETS = {
    "paper": dict(architecture="dp", image_width=64, image_dim=64, spatial_keypoints=32,
                  unet_down_dims=(256, 512, 1024), unet_kernel=5, time_dim=128),
    "cpu": dict(architecture="dp", image_width=12, image_dim=64, spatial_keypoints=32,
                unet_down_dims=(64, 128), unet_kernel=5, time_dim=32),
}
#: DP3 (Ze et al.), sizes of its dp3.yaml: point MLP 64-128-256 -> 64, state MLP 64-64, ConditionalUnet1D
#: (512, 1024, 2048), diffusion-step embedding 128; xyz only (its default: colour did not help in its ablation).
#: cpu: the encoder is already small (0.06 M), so the U-Net carries the parameter budget
DP3_PRESETS = {
    "paper": dict(architecture="dp3", point_mlp=(64, 128, 256), point_dim=64, state_dim=64,
                  unet_down_dims=(512, 1024, 2048), unet_kernel=5, time_dim=128),
    "cpu": dict(architecture="dp3", point_mlp=(64, 128, 256), point_dim=64, state_dim=64,
                unet_down_dims=(84, 168), unet_kernel=5, time_dim=32),
}
#: fields added to NetworkConfig after checkpoints were saved, with the value those checkpoints' networks had
FIELDS_ADDED_SINCE = {"base_position": False, "landmarks": 0, "wrist_vectors": 0}
#: NetworkConfig.preset(name, architecture): overrides of the defaults (every architecture has the same names)
ARCHITECTURE_PRESETS = {"e3flow": PRESETS, "dp": DP_PRESETS, "dp3": DP3_PRESETS}
assert all(sorted(p) == sorted(PRESETS) for p in ARCHITECTURE_PRESETS.values())


@dataclass
class NetworkConfig(DictConfig):
    """Sizes of the E3Flow network. Variants (fusion, widths, the baselines) are values here, never code copies.

    The baselines ("dp", "dp3") read n_obs_steps, unet_down_dims (the CNN U-Net's channels), unet_kernel,
    time_dim and n_times, DP also image_width, image_dim (its per-camera feature), spatial_keypoints, head_image,
    DP3 also point_mlp, point_dim, state_dim, point_colour; the other fields are E3Flow's alone.
    """

    architecture: str = "e3flow"
    """The network (ARCHITECTURES): "e3flow" (equivariant, this module), "dp" (Diffusion Policy: ResNet-18 image
    encoders + CNN U-Net), "dp3" (3D Diffusion Policy: PointNet-style cloud encoder + CNN U-Net); model/baselines.py."""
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
    landmarks: int = 0
    """Soft-attention centroids of the first encoder level's nodes given to the U-Net as exact position vectors
    (point_encoder.Landmarks; this project's addition, 0: none, the paper's encoder)."""
    wrist_vectors: int = 0
    """l=1 vectors the wrist image gives the U-Net in the gripper's frame (fusion.WristVectors; this project's
    addition, 0: none, the paper's network). Needs a fusion that reads the image."""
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
    base_position: bool = True
    """Give the network the robot base's position relative to the gripper (one more l=1 proprio channel). Without
    it a gripper-centred equivariant network cannot tell where the arm stands, yet where the expert puts things
    and which wrist poses the joint limits allow are fixed in the base frame."""
    unet_norm: str = "sequence"
    """The U-Net's norms (unet.UNET_NORMS): "sequence" takes statistics over the whole action sequence (time and
    channel groups), so the predicted velocity scales with its input; "step" normalises each time step alone."""
    unet_kernel: int = 5
    """Temporal kernel size."""
    time_dim: int = 128
    """Width of the time embedding."""
    n_times: int = 1
    """Time inputs of the denoiser: 1 (flow / diffusion), 2 (MeanFlow-style (r, t))."""
    spatial_keypoints: int = 32
    """DP: keypoints of the spatial-softmax pooling of each camera's ResNet map (robomimic's num_kp)."""
    head_image: bool = True
    """DP: also encode the head camera's colour image (observation 'head_image'), as DP's two-camera setting;
    False: the wrist image alone."""
    point_mlp: tuple[int, ...] = (64, 128, 256)
    """DP3: widths of the per-point MLP (Linear, LayerNorm, ReLU each) before max pooling."""
    point_dim: int = 64
    """DP3: width of the pooled cloud feature after its projection (DP3's encoder_output_dim)."""
    state_dim: int = 64
    """DP3: width of the proprioception MLP (DP3's state_mlp_size)."""
    point_colour: bool = False
    """DP3: read xyz + colour (6 columns) instead of xyz alone (DP3's use_pc_color; its default is False)."""

    def __post_init__(self):
        self.encoder_channels = tuple(self.encoder_channels)
        self.encoder_points = tuple(self.encoder_points)
        self.unet_down_dims = tuple(self.unet_down_dims)
        self.point_mlp = tuple(self.point_mlp)
        if self.architecture not in ARCHITECTURES:
            raise ValueError(f"NetworkConfig.architecture must be one of {ARCHITECTURES}, got {self.architecture!r}")
        if self.fusion not in FUSION_MODES:
            raise ValueError(f"NetworkConfig.fusion must be one of {FUSION_MODES}, got {self.fusion!r}")
        if self.wrist_vectors < 0 or (self.wrist_vectors and self.fusion == "none"):
            raise ValueError(f"NetworkConfig.wrist_vectors must be >= 0 and needs the wrist image (fusion 'fem' or "
                             f"'cat'), got {self.wrist_vectors!r} with fusion {self.fusion!r}")
        if self.unet_norm not in UNET_NORMS:
            raise ValueError(f"NetworkConfig.unet_norm must be one of {UNET_NORMS}, got {self.unet_norm!r}")
        if len(self.encoder_channels) != len(self.encoder_points):
            raise ValueError("NetworkConfig.encoder_channels and encoder_points need one entry per level")
        if self.lmax < 1:
            raise ValueError("NetworkConfig.lmax must be >= 1: positions and rotations are l=1 features")

    @classmethod
    def from_dict(cls, d: dict) -> "NetworkConfig":
        """From a saved config.json; a field added after it was written takes the value of the network it saved."""
        return super().from_dict({**FIELDS_ADDED_SINCE, **d})

    @classmethod
    def preset(cls, name: str, architecture: str = "e3flow", **overrides) -> "NetworkConfig":
        """'paper': the predecessor's (or the baseline paper's) sizes; 'cpu': small enough for tests and training on
        2 CPU cores, the baselines' at about E3Flow's cpu budget (ARCHITECTURE_PRESETS)."""
        if architecture not in ARCHITECTURE_PRESETS:
            raise ValueError(f"NetworkConfig.architecture must be one of {ARCHITECTURES}, got {architecture!r}")
        presets = ARCHITECTURE_PRESETS[architecture]
        if name not in presets:
            raise ValueError(f"unknown preset {name!r}; choose one of {sorted(presets)}")
        return cls(**{**presets[name], "architecture": architecture, **overrides})


def make_network(cfg: NetworkConfig) -> nn.Module:
    """The network ``cfg.architecture`` names: E3FlowNetwork, DPNetwork or DP3Network."""
    builders = {"e3flow": E3FlowNetwork, "dp": DPNetwork, "dp3": DP3Network}
    if cfg.architecture not in builders:
        raise ValueError(f"NetworkConfig.architecture must be one of {ARCHITECTURES}, got {cfg.architecture!r}")
    return builders[cfg.architecture](cfg)


class E3FlowNetwork(nn.Module):
    def __init__(self, cfg: NetworkConfig):
        super().__init__()
        self.cfg = cfg
        self.points = PointCloudEncoder(cfg.lmax, cfg.encoder_channels, cfg.encoder_points, cfg.visual_dim,
                                        cfg.knn_k, cfg.attention_heads, cfg.radial_basis, cfg.radial_cutoff,
                                        cfg.landmarks)
        self.fusion = Fusion(cfg.fusion, cfg.visual_dim, cfg.image_dim, cfg.attention_heads)
        self.image = ResNet18(cfg.image_dim, cfg.image_width) if self.fusion.uses_image else None
        self.wrist_vectors = WristVectors(cfg.lmax, cfg.image_dim, cfg.wrist_vectors) if cfg.wrist_vectors else None
        self.cond_channels = cfg.n_obs_steps * (cfg.visual_dim + cfg.landmarks + cfg.wrist_vectors + PROPRIO_CHANNELS
                                                + cfg.base_position)
        self.unet = SphericalTemporalUNet(cfg.lmax, ACTION_CHANNELS, self.cond_channels, cfg.unet_down_dims,
                                          cfg.unet_kernel, cfg.time_dim, cfg.n_times, norm=cfg.unet_norm)

    def encode(self, point_cloud, image, eef_pos, eef_rot, gripper, center, point_graph=None, base_pos=None,
               **extra) -> torch.Tensor:
        """Observation -> global irreps condition (B, n, n_obs_steps * (visual_dim + landmarks + wrist_vectors + 4 or
        5)). See the module docstring.

        point_graph (B, To, G) or None: every encoder level's graph of each cloud (PointCloudEncoder.forward).
        base_pos (B, 3): the robot base's position, required with ``base_position`` (ignored without).
        ``extra``: inputs other networks read (DP's head_image), ignored here.
        """
        B, To = point_cloud.shape[:2]
        if To != self.cfg.n_obs_steps:
            raise ValueError(f"expected {self.cfg.n_obs_steps} observation steps, got {To}")
        flat_center = center.repeat_interleave(To, dim=0)
        graph = None if point_graph is None else point_graph.flatten(0, 1)
        f = self.points(point_cloud.flatten(0, 1), flat_center, graph)  # (B*To, n, C + landmarks)
        f, marks = f.split([self.cfg.visual_dim, self.cfg.landmarks], dim=-1)
        tokens = pooled = None
        if self.image is not None:
            if image is None:
                raise ValueError(f"fusion {self.cfg.fusion!r} needs the eye-in-hand image")
            tokens, pooled = self.image(image.flatten(0, 1))
        parts = [self.fusion(f, tokens, pooled), marks]
        if self.wrist_vectors is not None:
            parts.append(self.wrist_vectors(pooled, eef_rot.flatten(0, 1)))
        f = torch.cat(parts, dim=-1).unflatten(0, (B, To))
        base = None
        if self.cfg.base_position:
            if base_pos is None:
                raise ValueError("NetworkConfig.base_position needs base_pos, the robot base's position (B, 3)")
            base = (base_pos - center).unsqueeze(1).expand(B, To, 3)
        proprio = proprio_to_irreps(eef_pos - center.unsqueeze(1), eef_rot, gripper, self.cfg.lmax, base)
        cond = torch.cat([f, proprio], dim=-1)  # (B, To, n, C + landmarks + wrist_vectors + 4 or 5)
        return cond.transpose(1, 2).flatten(2)

    def prepare(self, cond: torch.Tensor) -> list[torch.Tensor]:
        """The condition's FiLM modulations for every U-Net block: computed once per chunk, reused each step."""
        return self.unet.prepare(cond)

    def denoise(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor | None = None,
                prepared: list[torch.Tensor] | None = None) -> torch.Tensor:
        """x (B, T, n, 3), t (B, n_times) in [0, 1], cond (B, n, C_cond) or prepare(cond) -> (B, T, n, 3)."""
        return self.unet(x, t, cond, prepared)

    def predict(self, x: torch.Tensor, t: torch.Tensor, prepared: list[torch.Tensor]) -> torch.Tensor:
        """x (B, T, 10) normalised actions, t (B, n_times), prepared = prepare(cond) -> (B, T, 10): :meth:`denoise`
        on the actions' irreps (proprio.action_to_irreps), back to 10-D."""
        return irreps_to_action(self.denoise(action_to_irreps(x, self.cfg.lmax), t, prepared=prepared))
