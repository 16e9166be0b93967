"""E3FlowPolicy: the one API that training, evaluation, the twin and deployment call.

    policy = E3FlowPolicy(E3FlowConfig.preset("cpu"))
    out = policy.predict_action(obs)       # obs: str -> (B, To, *)  ->  "action" (B, Ta, 10), "action_pred" (B, T, 10)
    loss, info = policy.forward(batch)     # batch = obs + "action" (B, T, 10)
    policy.save_pretrained(path); E3FlowPolicy.from_pretrained(path, device="cuda")

Inputs may live on any device: ``predict_action`` and ``forward`` move them to the policy's (the one place that does),
and ``predict_action`` hands its actions back on the device of the observation.

Actions are absolute world-frame TCP poses: position (3), rotation columns 1 and 2 (3 + 3), gripper (1).
"""

from __future__ import annotations

import dataclasses

import json
import time
from collections import deque
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import nn

from contract.actions import ACTION_DIM, ACTION_PARTS, gram_schmidt
from contract.observation import ObservationHistory
from contract.rotations import quat_xyzw_to_matrix
from e3flow.config import E3FlowConfig
from e3flow.files import atomic_write
from e3flow.generative import make_method
from e3flow.model.network import make_network


class Normalizer(nn.Module):
    """SE(3)-compatible normalisation, fitted from data and saved with the policy; identity until fitted.

    Positions (cloud, eef of every step, actions) are centred on the latest eef position; the cloud and the eef
    are divided by one isotropic scale (``pos_scale``: every action and eef offset inside the unit ball), the
    action positions by their own (``action_pos_scale``: unit per-axis RMS, so that the chunk is not small beside
    the unit noise of the generative method; scalars, so rotations still commute); rotation columns are left
    alone; colour, gripper qpos, action gripper and image get a per-channel affine map to [-1, 1].
    """

    def __init__(self):
        super().__init__()
        self.register_buffer("pos_scale", torch.ones(()))
        self.register_buffer("action_pos_scale", torch.ones(()))
        for name, dim in (("colour", 3), ("gripper", 2), ("action_gripper", 1), ("image", 3)):
            self.register_buffer(f"{name}_offset", torch.zeros(dim))
            self.register_buffer(f"{name}_scale", torch.ones(dim))

    @torch.no_grad()
    def fit(self, point_cloud: torch.Tensor, eef_pos: torch.Tensor, gripper: torch.Tensor, action: torch.Tensor,
            image: torch.Tensor | None = None) -> None:
        """From training samples: point_cloud (S, To, N, 3|6), eef_pos (S, To, 3), gripper (S, To, 2),
        action (S, T, 10), image (S, To, 3, H, W) in [0, 1] or None."""
        center = eef_pos[:, -1]
        dist = torch.cat([(action[..., :3] - center[:, None]).norm(dim=-1).flatten(),
                          (eef_pos - center[:, None]).norm(dim=-1).flatten()])
        self.pos_scale.copy_(dist.max().clamp(min=1e-3))  # actions and proprio land in the unit ball
        offset = action[..., :3] - center[:, None]
        self.action_pos_scale.copy_(offset.square().mean().sqrt().clamp(min=1e-3))  # unit per-axis RMS

        def minmax(name, x):
            lo, hi = x.amin(0), x.amax(0)
            span = (hi - lo).clamp(min=1e-6)
            getattr(self, f"{name}_scale").copy_(2 / span)
            getattr(self, f"{name}_offset").copy_((hi + lo) / 2)

        if point_cloud.shape[-1] == 6:
            minmax("colour", point_cloud[..., 3:].reshape(-1, 3))
        minmax("gripper", gripper.reshape(-1, 2))
        minmax("action_gripper", action[..., 9:].reshape(-1, 1))
        if image is not None:
            minmax("image", image.transpose(2, -1).reshape(-1, 3))

    def _affine(self, name, x, inverse=False):
        off, sc = getattr(self, f"{name}_offset"), getattr(self, f"{name}_scale")
        return x / sc + off if inverse else (x - off) * sc

    def observation(self, obs: dict) -> tuple[dict, torch.Tensor]:
        """Raw observation dict -> (network inputs in the normalised, gripper-centred frame, the centre (B, 3)).

        The centre is the latest eef position; the network then gets center = 0.
        """
        eef = obs["robot0_eef_pos"]
        center = eef[:, -1]
        cloud = obs["point_cloud"]
        xyz = (cloud[..., :3] - center[:, None, None]) / self.pos_scale
        if cloud.shape[-1] == 6:
            xyz = torch.cat([xyz, self._affine("colour", cloud[..., 3:])], -1)
        image = obs["robot0_eye_in_hand_image"]
        image = self._affine("image", image.transpose(2, -1)).transpose(2, -1)
        out = dict(point_cloud=xyz, image=image, eef_pos=(eef - center[:, None]) / self.pos_scale,
                   eef_rot=quat_xyzw_to_matrix(obs["robot0_eef_quat"]),
                   gripper=self._affine("gripper", obs["robot0_gripper_qpos"]),
                   center=torch.zeros_like(center),
                   base_pos=(base_position(obs) - center) / self.pos_scale)
        if "head_image" in obs:  # DP's head camera, [0, 1] -> [-1, 1] (a fixed map: no statistics to fit or save)
            out["head_image"] = obs["head_image"] * 2 - 1
        return out, center

    def action(self, action: torch.Tensor, center: torch.Tensor) -> torch.Tensor:
        pos = (action[..., :3] - center[:, None]) / self.action_pos_scale
        return torch.cat([pos, action[..., 3:9], self._affine("action_gripper", action[..., 9:])], -1)

    def unnormalize_action(self, x: torch.Tensor, center: torch.Tensor) -> torch.Tensor:
        pos = x[..., :3] * self.action_pos_scale + center[:, None]
        return torch.cat([pos, gram_schmidt(x[..., 3:9]), self._affine("action_gripper", x[..., 9:], inverse=True)], -1)


def base_position(obs: dict) -> torch.Tensor:
    """The robot base's position (B, 3): the optional input "robot0_base_pos" (B, To, 3), else the world origin,
    which is the base in every observation here (envs/twin.py's frames; the rig's calibration is in the base
    frame, deploy/cameras.py)."""
    if "robot0_base_pos" in obs:
        return obs["robot0_base_pos"][:, -1]
    return torch.zeros_like(obs["robot0_eef_pos"][:, -1])


def validate_observation(obs: dict, cfg: E3FlowConfig, needs_image: bool) -> None:
    """Clear errors for missing keys, wrong shapes, NaNs and empty clouds, naming the key."""
    To = cfg.n_obs_steps
    expected = {"point_cloud": None, "robot0_eef_pos": (3,), "robot0_eef_quat": (4,), "robot0_gripper_qpos": (2,)}
    if needs_image:
        expected["robot0_eye_in_hand_image"] = (3, None, None)
    # DP's head camera (NetworkConfig.head_image): required by that network, checked wherever it is given to "dp"
    if cfg.network.architecture == "dp" and (cfg.network.head_image or "head_image" in obs):
        expected["head_image"] = (3, None, None)
    if "robot0_base_pos" in obs:
        expected["robot0_base_pos"] = (3,)
    B = None
    for key, tail in expected.items():
        if key not in obs:
            raise KeyError(f"observation is missing {key!r} (has {sorted(obs)})")
        x = obs[key]
        if not torch.is_tensor(x):
            raise TypeError(f"observation {key!r} must be a torch tensor, got {type(x).__name__}")
        if key == "point_cloud":
            if x.dim() != 4 or x.shape[-1] not in (3, 6):
                raise ValueError(f"observation 'point_cloud' must be (B, To, N, 3 or 6), got {tuple(x.shape)}")
            if x.shape[2] == 0:
                raise ValueError("observation 'point_cloud' is empty (N = 0)")
        elif x.dim() != 2 + len(tail) or any(t is not None and s != t for s, t in zip(x.shape[2:], tail)):
            raise ValueError(f"observation {key!r} must be (B, To, {', '.join('*' if t is None else str(t) for t in tail)}),"
                             f" got {tuple(x.shape)}")
        if x.shape[1] != To:
            raise ValueError(f"observation {key!r} has {x.shape[1]} steps, the policy needs n_obs_steps = {To}")
        if B is not None and x.shape[0] != B:
            raise ValueError(f"observation {key!r} has batch {x.shape[0]}, other keys have {B}")
        B = x.shape[0]
        if not torch.isfinite(x).all():
            raise ValueError(f"observation {key!r} contains NaN or inf")


def centre_crop(image: torch.Tensor, size: int | None) -> torch.Tensor:
    """(..., H, W) -> (..., size, size) centre crop; images already at most size pass unchanged."""
    H, W = image.shape[-2:]
    if size is None or (H <= size and W <= size):
        return image
    if H < size or W < size:
        raise ValueError(f"wrist image is {H}x{W}: it must be at least image_crop = {size} pixels on each side")
    y0, x0 = (H - size) // 2, (W - size) // 2
    return image[..., y0: y0 + size, x0: x0 + size]


class E3FlowPolicy(nn.Module):
    def __init__(self, config: E3FlowConfig):
        super().__init__()
        self.config = config
        self.network = make_network(config.network)  # E3Flow's, or a baseline's (NetworkConfig.architecture)
        self.normalizer = Normalizer()
        self.method = make_method(config)
        self.reset()

    # ---- inference ---------------------------------------------------------------------------------------
    def _model(self, cond):
        """The method's model(x, t) on 10-D actions; the condition's FiLM terms are computed here, once."""
        prepared = self.network.prepare(cond)
        return lambda x, t: self.network.predict(x, t, prepared)

    def _encode(self, obs: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """Raw observation (B, To, *) on the policy's device -> (condition, centre (B, 3)); the same at training
        and inference: wrist image centre-cropped to image_crop, normalised, encoded."""
        if "robot0_eye_in_hand_image" in obs:
            obs = {**obs, "robot0_eye_in_hand_image": centre_crop(obs["robot0_eye_in_hand_image"], self.config.image_crop)}
        net_obs, center = self.normalizer.observation(obs)
        return self.network.encode(**net_obs, point_graph=obs.get("point_graph")), center

    def _device_dtype(self, obs):
        p = next(self.parameters())
        return {k: (v.to(device=p.device, dtype=p.dtype) if v.is_floating_point() else v.to(p.device))
                if torch.is_tensor(v) else v for k, v in obs.items()}

    @torch.inference_mode()  # cpu preset RF-10 chunk 106 -> 96 ms against no_grad, measured side by side
    def predict_action(self, obs: dict, noise: torch.Tensor | None = None,
                       step_noise: torch.Tensor | None = None) -> dict:
        """obs: str -> (B, To, *) -> {"action": (B, n_action_steps, 10), "action_pred": (B, horizon, 10), "timing"}.

        ``noise`` is the initial sample x0 (B, horizon, 10) in the normalised, gripper-centred action space, or
        (B, n_samples, horizon, 10) when the config averages n_samples > 1 chunks; ``step_noise`` (B, steps,
        horizon, 10) fixes DDPM's per-step noise (n_samples 1). The observation is encoded once.
        """
        validate_observation(obs, self.config, self.network.image is not None)
        caller_device = obs["robot0_eef_pos"].device
        obs = self._device_dtype(obs)
        t0 = time.perf_counter()
        cond, center = self._encode(obs)
        t1 = time.perf_counter()
        B, T, K = center.shape[0], self.config.horizon, self.config.n_samples
        shape = (B, T, ACTION_DIM) if K == 1 else (B, K, T, ACTION_DIM)
        if noise is None:
            noise = self.config.noise_scale * torch.randn(shape, device=center.device, dtype=center.dtype)
        elif noise.shape != shape:
            raise ValueError(f"noise must be {'(B, horizon, 10)' if K == 1 else '(B, n_samples, horizon, 10)'} = "
                             f"{shape}, got {tuple(noise.shape)}")
        if K > 1 and step_noise is not None:
            raise ValueError("step_noise fixes one chunk's DDPM noise: it needs n_samples = 1")
        if K > 1:  # K samples per observation: the condition is encoded once and repeated
            cond, center, noise = cond.repeat_interleave(K, 0), center.repeat_interleave(K, 0), noise.flatten(0, 1)
        pred = self.normalizer.unnormalize_action(self.method.sample(self._model(cond), noise, step_noise), center)
        if K > 1:  # averaged after unnormalising: positions in metres, the rotation's columns, the finger opening
            pred = pred.view(B, K, T, ACTION_DIM).mean(1)
            pred = torch.cat([pred[..., :3], gram_schmidt(pred[..., 3:9]), pred[..., 9:]], -1)  # a rotation again
        self._check_finite(pred)
        start = self.config.n_obs_steps - 1
        t2 = time.perf_counter()
        pred = pred.to(caller_device)
        return {"action": pred[:, start: start + self.config.n_action_steps], "action_pred": pred,
                "timing": {"encode_ms": 1e3 * (t1 - t0), "total_ms": 1e3 * (t2 - t0)}}

    def _check_finite(self, pred: torch.Tensor) -> None:
        """A non-finite action must never reach an arm: name the action parts, and the first non-finite
        weight or normaliser entry if there is one (else the rotation columns came out degenerate)."""
        ok = torch.isfinite(pred)
        if ok.all():
            return
        parts = [name for name, cols in ACTION_PARTS.items() if not ok[..., cols].all()]
        culprit = next((n for n, t in self.state_dict().items()
                        if t.is_floating_point() and not torch.isfinite(t).all()), None)
        cause = f"the policy's {culprit!r} holds NaN or inf" if culprit else "no weight is non-finite"
        raise ValueError(f"predict_action: the predicted {', '.join(parts)} is NaN or inf ({cause})")

    def set_execution(self, n_action_steps: int | None = None, num_inference_steps: int | None = None,
                      noise_scale: float | None = None, n_samples: int | None = None) -> None:
        """Change how the trained policy is executed, not what it learnt: the executed steps per chunk, the
        sampling steps, the initial noise's scale and the chunks averaged per observation (None keeps the
        config's). Validated like the config."""
        given = dict(n_action_steps=n_action_steps, num_inference_steps=num_inference_steps, noise_scale=noise_scale,
                     n_samples=n_samples)
        changes = {k: v for k, v in given.items() if v is not None}
        if changes:
            self.config = dataclasses.replace(self.config, **changes)
            self.method = make_method(self.config)  # the sampler holds its step count
            self.reset()

    def reset(self) -> None:
        """Clear the observation and action queues (call at every episode start)."""
        self._obs_history = ObservationHistory(self.config.n_obs_steps)
        self._action_queue: deque = deque()

    @torch.inference_mode()
    def select_action(self, obs: dict) -> torch.Tensor:
        """One step at a time: obs str -> (B, *) -> action (B, 10); a new chunk when the queue runs dry."""
        self._obs_history.push(obs)
        if not self._action_queue:
            self._action_queue.extend(self.predict_action(self._obs_history.stacked())["action"].unbind(1))
        return self._action_queue.popleft()

    # ---- training ----------------------------------------------------------------------------------------
    def forward(self, batch: dict) -> tuple[torch.Tensor, dict]:
        """batch = obs (B, To, *) + "action" (B, horizon, 10), optionally "noise" (B, horizon, 10), "noise_times"
        (B, 3) and "point_graph" (B, To, G), every encoder level's graph (DemoDataset) -> (loss, info)."""
        if "action" not in batch:
            raise KeyError("batch is missing 'action'")
        if batch["action"].shape[1:] != (self.config.horizon, ACTION_DIM):
            raise ValueError(f"batch 'action' must be (B, {self.config.horizon}, 10), got {tuple(batch['action'].shape)}")
        validate_observation(batch, self.config, self.network.image is not None)
        batch = self._device_dtype(batch)
        cond, center = self._encode(batch)
        a = self.normalizer.action(batch["action"], center)
        # the batch's own per-sample noise when the data draws it (DemoDataset(sample_noise=True)), else drawn here
        x0 = batch["noise"] if "noise" in batch else torch.randn_like(a)
        loss = self.method.loss(self._model(cond), a, x0, batch.get("noise_times"))
        return loss, {"loss": loss.item()}

    # ---- checkpoints -------------------------------------------------------------------------------------
    def save_pretrained(self, path: str | Path) -> None:
        """Write config.json + model.safetensors (weights and normaliser) into the folder ``path``, atomically."""
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        state = {k: v.detach().contiguous().cpu() for k, v in self.state_dict().items()}
        atomic_write(path / "model.safetensors", lambda f: save_file(state, f))
        atomic_write(path / "config.json", lambda f: Path(f).write_text(json.dumps(self.config.to_dict(), indent=2)))

    @classmethod
    def from_pretrained(cls, path: str | Path, device: str | torch.device = "cpu") -> "E3FlowPolicy":
        """The policy saved in the folder ``path`` (any device's checkpoint), in eval mode on ``device``."""
        path = Path(path)
        for name in ("config.json", "model.safetensors"):
            if not (path / name).is_file():
                raise FileNotFoundError(f"{path}: no {name} (not an E3Flow checkpoint folder)")
        try:
            config = E3FlowConfig.from_dict(json.loads((path / "config.json").read_text()))
        except (json.JSONDecodeError, TypeError, ValueError) as e:
            raise ValueError(f"{path / 'config.json'}: {e}") from e
        policy = cls(config)
        try:
            state = load_file(str(path / "model.safetensors"))  # saved from CPU tensors, loaded onto the CPU
        except (SafetensorError, OSError) as e:
            raise ValueError(f"{path / 'model.safetensors'}: not a readable safetensors file ({e})") from e
        own = policy.state_dict()
        missing, unexpected = sorted(set(own) - set(state)), sorted(set(state) - set(own))
        if missing or unexpected:
            raise ValueError(f"{path / 'model.safetensors'} does not match config.json: missing {missing[:5]},"
                             f" unexpected {unexpected[:5]}")
        for k, v in state.items():
            if v.shape != own[k].shape:
                raise ValueError(f"{path / 'model.safetensors'}: {k} has shape {tuple(v.shape)},"
                                 f" config.json implies {tuple(own[k].shape)}")
        policy.load_state_dict(state)
        return policy.to(device).eval()

