"""E3FlowConfig: the policy's typed configuration (saved as config.json with every checkpoint)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from e3flow.errors import DictConfig
from e3flow.model.network import NetworkConfig

METHODS = ("rectified_flow", "ddpm", "ddim", "meanflow", "alphaflow")
#: inference steps when ``num_inference_steps`` is None (the paper's Tables 2 and 5)
DEFAULT_STEPS = {"rectified_flow": 10, "ddpm": 100, "ddim": 10, "meanflow": 1, "alphaflow": 1}
#: what the network may predict per method (generative.RectifiedFlow, Diffusion); MeanFlow's is fixed
PREDICTIONS = {"rectified_flow": ("sample", "velocity"), "ddpm": ("sample", "epsilon"), "ddim": ("sample", "epsilon")}


@dataclass
class E3FlowConfig(DictConfig):
    """Every knob of the policy. Variants of the paper's tables are values of ``method`` and ``fusion``."""

    n_obs_steps: int = 2
    """Observation steps To fed to the network."""
    horizon: int = 16
    """Predicted action steps T."""
    n_action_steps: int = 8
    """Executed steps per chunk (actions To-1 .. To-1+n_action_steps-1 of the prediction)."""
    method: str = "rectified_flow"
    """Generative method: 'rectified_flow', 'ddpm', 'ddim' (the SDP baseline), 'meanflow', 'alphaflow' (one-step)."""
    num_inference_steps: int | None = None
    """Sampling steps; None picks the method's default (RF 10, DDPM 100, DDIM 10, MeanFlow/alpha-Flow 1)."""
    noise_scale: float = 1.0
    """Scale of the initial sample x0 at inference (a temperature; training always draws N(0, I)): 1 samples the
    learnt distribution, below 1 nearer its central chunk, 0 is deterministic."""
    n_samples: int = 1
    """Chunks sampled per observation (each from its own initial noise) and averaged into the executed one: their
    mean, where the sampled chunks spread about it (StackBlocks' places: 6-8 mm about a mean 9-12 mm off)."""
    prediction: str = "sample"
    """The network's output: 'sample' (the clean action chunk) for rectified flow and DDPM/DDIM, or rectified
    flow's 'velocity', or DDPM/DDIM's 'epsilon' (the noise; unstable with this schedule: generative.Diffusion).
    MeanFlow and alpha-Flow predict their average velocity and ignore it."""
    num_train_timesteps: int = 100
    """Diffusion steps of the DDPM/DDIM noise schedule (squared cosine)."""
    meanflow_ratio: float = 0.25
    """MeanFlow / alpha-Flow: fraction of training samples with r < t (the rest are plain flow matching)."""
    alpha: float = 0.5
    """alpha-Flow: interpolation between trajectory flow matching (1) and MeanFlow (-> 0)."""
    image_crop: int | None = 76
    """Wrist images larger than this are centre-cropped to image_crop x image_crop (no resizing); training's
    random crop (DemoDataset augment) has the same size, so the network sees one image scale. None: no crop."""
    fusion: str = "fem"
    """Image fusion: 'fem', 'cat', 'none' (point cloud only). The source of truth for network.fusion (E3Flow's
    network only: the baselines "dp" and "dp3" ignore it)."""
    network: NetworkConfig = field(default_factory=NetworkConfig)
    """Network sizes."""

    def __post_init__(self):
        if isinstance(self.network, dict):
            self.network = NetworkConfig.from_dict(self.network)
        if self.method not in METHODS:
            raise ValueError(f"E3FlowConfig.method must be one of {METHODS}, got {self.method!r}")
        allowed = PREDICTIONS.get(self.method, PREDICTIONS["rectified_flow"])
        if self.prediction not in allowed:
            raise ValueError(f"E3FlowConfig.prediction must be one of {allowed} for method {self.method!r}, "
                             f"got {self.prediction!r}")
        if self.n_obs_steps < 1 or self.n_action_steps < 1:
            raise ValueError("E3FlowConfig.n_obs_steps and n_action_steps must be >= 1")
        if self.n_obs_steps - 1 + self.n_action_steps > self.horizon:
            raise ValueError(f"E3FlowConfig: n_obs_steps - 1 + n_action_steps ({self.n_obs_steps - 1 + self.n_action_steps})"
                             f" exceeds horizon ({self.horizon})")
        if self.image_crop is not None and self.image_crop < 8:
            raise ValueError(f"E3FlowConfig.image_crop must be None or >= 8 pixels, got {self.image_crop}")
        if not 0.0 <= self.noise_scale <= 1.0:
            raise ValueError(f"E3FlowConfig.noise_scale must be in [0, 1], got {self.noise_scale}")
        if self.n_samples < 1:
            raise ValueError(f"E3FlowConfig.n_samples must be >= 1, got {self.n_samples}")
        if self.num_inference_steps is not None and self.num_inference_steps < 1:
            raise ValueError("E3FlowConfig.num_inference_steps must be >= 1")
        if self.method in ("ddpm", "ddim") and self.steps > self.num_train_timesteps:
            raise ValueError("E3FlowConfig.num_inference_steps cannot exceed num_train_timesteps")
        # one source of truth for what both the policy and the network need; a copy, so that a NetworkConfig
        # shared by several policy configs is never changed behind their back
        self.network = dataclasses.replace(self.network, fusion=self.fusion, n_obs_steps=self.n_obs_steps,
                                           n_times=2 if self.method in ("meanflow", "alphaflow") else 1)

    @property
    def steps(self) -> int:
        return self.num_inference_steps or DEFAULT_STEPS[self.method]

    @classmethod
    def preset(cls, name: str, architecture: str = "e3flow", network: dict | None = None, **overrides) -> "E3FlowConfig":
        """'paper' or 'cpu' network sizes of ``architecture`` (NetworkConfig.architecture: "e3flow", or the baselines
        "dp", "dp3"), ``network`` overriding some of them (``{"landmarks": 8}``); any other field can be overridden
        (``method="ddpm"``...). The method is not the architecture's: DP's papers sample with DDPM-100 / DDIM-10,
        DP3 with DDIM-10, so pass ``method`` for their setting."""
        return cls(network=NetworkConfig.preset(name, architecture=architecture, **(network or {})), **overrides)
