"""Training sequences from demonstration files (envs/collect.py and MimicGen/robomimic files with the same keys).

    ds = DemoDataset("data/stack_blocks.hdf5", horizon=16, n_obs_steps=2, n_demos=50, seed=0, split="train")
    sample = ds[i]    # obs keys (To, *) + "action" (T, 10), float32 tensors; images (To, 3, 84, 84) in [0, 1]

Sample i starts at step t of a demo: observations t .. t+To-1, actions t .. t+T-1 (the policy executes actions
To-1 .. To-1+Ta-1 of them), padded at the episode's ends by repeating the first / last step.
"""

from __future__ import annotations

import contextlib
import math
from pathlib import Path

import h5py
import numpy as np
import torch

from contract.observation import OBS_KEYS


@contextlib.contextmanager
def read_hdf5(path: str | Path):
    """``h5py.File(path, "r")`` whose OSErrors name the file (h5py's own, for a file that is not HDF5, is truncated
    or has an unreadable chunk, do not)."""
    try:
        with h5py.File(path, "r") as f:
            yield f
    except OSError as e:
        raise OSError(f"{path}: not a readable HDF5 file ({e})") from e


def _rot_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], np.float32)


def _quat_mul_xyzw(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    x1, y1, z1, w1 = np.moveaxis(q1, -1, 0)
    x2, y2, z2, w2 = np.moveaxis(q2, -1, 0)
    return np.stack([w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2, w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                     w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2, w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2], -1)


class DemoDataset(torch.utils.data.Dataset):
    def __init__(self, path: str | Path, horizon: int = 16, n_obs_steps: int = 2, n_demos: int | None = None,
                 seed: int = 0, split: str = "train", augment: bool = False, max_yaw_deg: float = 90.0,
                 crop: int = 76):
        self.path, self.horizon, self.n_obs_steps = Path(path), horizon, n_obs_steps
        self.augment, self.max_yaw, self.crop = augment, math.radians(max_yaw_deg), crop
        if not self.path.is_file():
            raise FileNotFoundError(f"no demonstration file at {self.path}")
        with read_hdf5(self.path) as f:
            if "data" not in f:
                raise KeyError(f"{self.path}: no 'data' group (not a robomimic-layout file)")
            names = self._split(f, split)
            names = self._subset(names, n_demos, seed)
            self.demos = [self._load(f, name) for name in names]
        self.index = [(d, t) for d, demo in enumerate(self.demos) for t in range(-(n_obs_steps - 1), len(demo["action"]) - n_obs_steps + 1)]

    def _split(self, f, split: str) -> list[str]:
        demos = sorted(f["data"], key=lambda n: int(n.split("_")[-1]))
        key = f"mask/{'valid' if split == 'valid' else 'train'}"
        if split == "all" or key not in f:
            return demos
        return [n.decode() if isinstance(n, bytes) else n for n in f[key][:]]

    @staticmethod
    def _subset(names: list[str], n_demos: int | None, seed: int) -> list[str]:
        """A seeded random subset (not the first n): the same n_demos and seed give the same demos."""
        if n_demos is None or n_demos >= len(names):
            return names
        rng = np.random.default_rng(seed)
        return sorted(rng.choice(names, size=n_demos, replace=False).tolist(), key=lambda n: int(n.split("_")[-1]))

    def _load(self, f, name: str) -> dict:
        g = f["data"][name]
        if "actions" not in g:
            raise KeyError(f"{self.path}: data/{name} has no 'actions'")
        out = {"action": g["actions"][:].astype(np.float32)}
        if out["action"].ndim != 2 or out["action"].shape[1] != 10:
            raise ValueError(f"{self.path}: data/{name}/actions must be (T, 10) absolute poses, got {out['action'].shape}")
        for key in OBS_KEYS:
            if f"obs/{key}" not in g:
                raise KeyError(f"{self.path}: data/{name}/obs is missing {key!r}")
            out[key] = g["obs"][key][:]
            if len(out[key]) != len(out["action"]):
                raise ValueError(f"{self.path}: data/{name}/obs/{key} has {len(out[key])} steps, actions have "
                                 f"{len(out['action'])}")
        for key, arr in out.items():  # once, at loading: a NaN in a demo would poison every step trained on it
            if arr.dtype.kind == "f" and not np.isfinite(arr).all():
                step = int(np.nonzero(~np.isfinite(arr).reshape(len(arr), -1).all(1))[0][0])
                where = "actions" if key == "action" else f"obs/{key}"
                raise ValueError(f"{self.path}: data/{name}/{where} holds NaN or inf (first at step {step})")
        return out

    def __len__(self) -> int:
        return len(self.index)

    def _window(self, arr: np.ndarray, start: int, length: int) -> np.ndarray:
        idx = np.clip(np.arange(start, start + length), 0, len(arr) - 1)  # pad by repeating the ends
        return arr[idx]

    def __getitem__(self, i: int) -> dict:
        d, t = self.index[i]
        demo = self.demos[d]
        To = self.n_obs_steps
        sample = {k: self._window(demo[k], t, To).astype(np.float32) for k in OBS_KEYS if k != "robot0_eye_in_hand_image"}
        image = self._window(demo["robot0_eye_in_hand_image"], t, To).astype(np.float32) / 255.0
        sample["action"] = self._window(demo["action"], t, self.horizon).copy()
        if self.augment:
            sample, image = self._augment(sample, image)
        sample["robot0_eye_in_hand_image"] = np.ascontiguousarray(image.transpose(0, 3, 1, 2))
        return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in sample.items()}

    def _augment(self, s: dict, image: np.ndarray):
        """Rotation about the current gripper (yaw about world z), applied to cloud, proprio and actions alike;
        a random crop of the wrist image, resized back by padding-free nearest sampling."""
        rng = np.random
        R = _rot_z(rng.uniform(-self.max_yaw, self.max_yaw))
        c = s["robot0_eef_pos"][-1].copy()
        s["point_cloud"][..., :3] = (s["point_cloud"][..., :3] - c) @ R.T + c
        s["robot0_eef_pos"] = (s["robot0_eef_pos"] - c) @ R.T + c
        half = math.atan2(R[1, 0], R[0, 0]) / 2
        qz = np.array([0, 0, math.sin(half), math.cos(half)], np.float32)
        s["robot0_eef_quat"] = _quat_mul_xyzw(np.broadcast_to(qz, s["robot0_eef_quat"].shape), s["robot0_eef_quat"])
        a = s["action"]
        a[:, :3] = (a[:, :3] - c) @ R.T + c
        a[:, 3:6] = a[:, 3:6] @ R.T
        a[:, 6:9] = a[:, 6:9] @ R.T
        H = image.shape[1]
        y0, x0 = rng.randint(0, H - self.crop + 1, 2)
        idx = np.round(np.linspace(0, self.crop - 1, H)).astype(int)
        image = image[:, y0 + idx][:, :, x0 + idx]
        return s, image

    def normalizer_stats(self) -> dict:
        """Everything Normalizer.fit needs, from this split's samples (cloud subsampled to keep it light)."""
        n = len(self)
        pick = np.linspace(0, n - 1, min(n, 512)).astype(int)
        samples = [self[int(i)] for i in pick]
        stack = lambda k: torch.stack([s[k] for s in samples])
        return dict(point_cloud=stack("point_cloud")[:, :, ::8], eef_pos=stack("robot0_eef_pos"),
                    gripper=stack("robot0_gripper_qpos"), action=stack("action"),
                    image=stack("robot0_eye_in_hand_image"))
