"""Training sequences from demonstration files (envs/collect.py and MimicGen/robomimic files with the same keys).

    ds = DemoDataset("data/stack_blocks.hdf5", horizon=16, n_obs_steps=2, n_demos=50, seed=0, split="train")
    sample = ds[i]    # obs keys (To, *) + "action" (T, 10), float32 tensors; images (To, 3, 84, 84) in [0, 1]

Sample i starts at step t of a demo: observations t .. t+To-1, actions t .. t+T-1 (the policy executes actions
To-1 .. To-1+Ta-1 of them), padded at the episode's ends by repeating the first / last step.

A sample's randomness (its augmentation and, with ``sample_noise``, the generative method's noise "noise" (T, 10) and
uniforms "noise_times" (3,)) is drawn from its own generator, seeded by (seed, epoch, i): a sample is the same
whichever batch, DataLoader worker or DDP rank draws it, and a resumed epoch needs no RNG state (``set_epoch``).

Memory (``in_memory``): None (auto) holds every array of the selected demos in RAM when their uncompressed bytes
(from the file's metadata) times the processes of this machine that each load a copy (torchrun's LOCAL_WORLD_SIZE)
stay under a quarter of the available RAM (MemAvailable of /proc/meminfo); else every sample is read from the file,
opened once in each process that reads (a DataLoader worker opens its own, never a handle inherited over fork).

Point graphs (``point_graph``, a function of centred positions (B, N, 3) -> (B, G) integers, e.g. the encoder's
``point_graph``, every level's samples and neighbours): computed once per frame at loading, for each of the To centres a frame is seen from (the
gripper of that frame or of a later one in the window), and returned as "point_graph" (To, G). They depend only on
distances to the gripper, which the augmentation (a rigid rotation of the whole scene) keeps, so they hold for the
augmented cloud too.
"""

from __future__ import annotations

import contextlib
import math
import os
from pathlib import Path
from typing import Callable

import h5py
import numpy as np
import torch

from contract.actions import ACTION_PARTS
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


def available_ram_bytes() -> int:
    """MemAvailable of /proc/meminfo (what can be allocated without swapping), else the free physical pages."""
    with contextlib.suppress(OSError, StopIteration, ValueError):
        with open("/proc/meminfo") as f:
            return 1024 * int(next(line for line in f if line.startswith("MemAvailable:")).split()[1])
    return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")


def _file_key(key: str) -> str:
    """A sample key -> its dataset in a demo group."""
    return "actions" if key == "action" else f"obs/{key}"


class DemoDataset(torch.utils.data.Dataset):
    def __init__(self, path: str | Path, horizon: int = 16, n_obs_steps: int = 2, n_demos: int | None = None,
                 seed: int = 0, split: str = "train", augment: bool = False, max_yaw_deg: float = 90.0,
                 crop: int = 76, in_memory: bool | None = None, sample_noise: bool = False,
                 point_graph: Callable[[torch.Tensor], torch.Tensor] | None = None, head_image: bool = False):
        self.path, self.horizon, self.n_obs_steps = Path(path), horizon, n_obs_steps
        self.want_head_image = head_image  # read and served only for a policy that uses it (DP)
        self.augment, self.max_yaw, self.crop = augment, math.radians(max_yaw_deg), crop
        self.seed, self.epoch, self.sample_noise = seed, 0, sample_noise
        self._file, self._file_pid = None, None  # the lazily opened file of the process that reads (not in_memory)
        if not self.path.is_file():
            raise FileNotFoundError(f"no demonstration file at {self.path}")
        with read_hdf5(self.path) as f:
            if "data" not in f:
                raise KeyError(f"{self.path}: no 'data' group (not a robomimic-layout file)")
            names = self._split(f, split)
            self.names = self._subset(names, n_demos, seed)
            self.in_memory = self.fits_in_memory(f, self.names) if in_memory is None else in_memory
            demos = [self._load(f, name) for name in self.names]  # every array checked once, kept if in_memory
        self.lengths = [len(demo["action"]) for demo in demos]
        self.head_image = head_image and all("head_image" in demo for demo in demos)  # where every demo has it
        self.graphs = None if point_graph is None else [self._graphs(demo, point_graph) for demo in demos]
        self.demos = demos if self.in_memory else None
        self.index = [(d, t) for d, T in enumerate(self.lengths) for t in range(-(n_obs_steps - 1), T - n_obs_steps + 1)]

    @staticmethod
    def fits_in_memory(f, names: list[str]) -> bool:
        """The module docstring's rule: the demos' uncompressed bytes x this machine's processes < RAM / 4."""
        size = sum(f["data"][name][_file_key(key)].nbytes for name in names for key in ("action", *OBS_KEYS)
                   if _file_key(key) in f["data"][name])
        copies = int(os.environ.get("LOCAL_WORLD_SIZE", 1))
        return size * copies < available_ram_bytes() / 4

    def set_epoch(self, epoch: int) -> None:
        """The epoch of the samples' random draws (before the epoch's DataLoader starts its workers)."""
        self.epoch = epoch

    @staticmethod
    def _split(f, split: str) -> list[str]:
        demos = sorted(f["data"], key=lambda n: int(n.split("_")[-1]))
        key = f"mask/{'valid' if split == 'valid' else 'train'}"
        if split == "all" or key not in f:
            return demos
        return [n.decode() if isinstance(n, bytes) else n for n in f[key][:]]

    @classmethod
    def names_in(cls, path: str | Path, split: str = "train", n_demos: int | None = None, seed: int = 0) -> list[str]:
        """The demos (data/demo_i names) a DemoDataset of these arguments reads, without loading them."""
        with read_hdf5(Path(path)) as f:
            return cls._subset(cls._split(f, split), n_demos, seed)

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
            if _file_key(key) not in g:
                raise KeyError(f"{self.path}: data/{name}/obs is missing {key!r}")
            out[key] = g[_file_key(key)][:]
            if len(out[key]) != len(out["action"]):
                raise ValueError(f"{self.path}: data/{name}/obs/{key} has {len(out[key])} steps, actions have "
                                 f"{len(out['action'])}")
        if self.want_head_image and _file_key("head_image") in g:  # optional: the head camera (T, H, W, 3) uint8
            out["head_image"] = g[_file_key("head_image")][:]
            if len(out["head_image"]) != len(out["action"]):
                raise ValueError(f"{self.path}: data/{name}/obs/head_image has {len(out['head_image'])} steps, "
                                 f"actions have {len(out['action'])}")
        for key, arr in out.items():  # once, at loading: a NaN in a demo would poison every step trained on it
            if arr.dtype.kind == "f" and not np.isfinite(arr).all():
                step = int(np.nonzero(~np.isfinite(arr).reshape(len(arr), -1).all(1))[0][0])
                raise ValueError(f"{self.path}: data/{name}/{_file_key(key)} holds NaN or inf (first at step {step})")
        return out

    @torch.no_grad()
    def _graphs(self, demo: dict, point_graph, chunk: int = 32) -> np.ndarray:
        """(To, T, G) int16: [o, f] = point_graph of frame f centred on the gripper of frame min(f + o, T - 1)."""
        pos = torch.from_numpy(demo["point_cloud"][..., :3].astype(np.float32))
        eef = torch.from_numpy(demo["robot0_eef_pos"].astype(np.float32))
        T, N = pos.shape[:2]
        if N > np.iinfo(np.int16).max:
            raise ValueError(f"{self.path}: point graphs are stored as int16; clouds of {N} points are too large")
        out = []
        for o in range(self.n_obs_steps):
            centre = eef[torch.clamp(torch.arange(T) + o, max=T - 1)]
            out.append(torch.cat([point_graph(pos[i:i + chunk] - centre[i:i + chunk, None])
                                  for i in range(0, T, chunk)]))
        return torch.stack(out).to(torch.int16).numpy()  # indices < 32768 points

    def __len__(self) -> int:
        return len(self.index)

    def _window(self, d: int, key: str, start: int, length: int) -> np.ndarray:
        """Steps start .. start+length-1 of demo d's array ``key``, padded by repeating the ends."""
        idx = np.clip(np.arange(start, start + length), 0, self.lengths[d] - 1)
        if self.in_memory:
            return self.demos[d][key][idx]
        lo = idx[0]  # h5py reads a slice; the padding repeats rows of it
        return self._h5()["data"][self.names[d]][_file_key(key)][lo: idx[-1] + 1][idx - lo]

    def _h5(self):
        """This process's own handle on the file (a forked DataLoader worker opens its own)."""
        if self._file_pid != os.getpid():
            self._file, self._file_pid = h5py.File(self.path, "r"), os.getpid()
        return self._file

    def __getstate__(self):  # a spawned worker opens its own file too
        return {**self.__dict__, "_file": None, "_file_pid": None}

    def __getitem__(self, i: int) -> dict:
        d, t = self.index[i]
        To = self.n_obs_steps
        sample = {k: self._window(d, k, t, To).astype(np.float32) for k in OBS_KEYS if k != "robot0_eye_in_hand_image"}
        image = self._window(d, "robot0_eye_in_hand_image", t, To).astype(np.float32) / 255.0
        sample["action"] = self._window(d, "action", t, self.horizon).astype(np.float32)
        if self.graphs is not None:
            frames = np.clip(np.arange(t, t + To), 0, self.lengths[d] - 1)
            sample["point_graph"] = self.graphs[d][frames[-1] - frames, frames]  # (To, G): each seen from the last
        rng = np.random.default_rng((self.seed, self.epoch, i))  # this sample's own draws (module docstring)
        if self.augment:
            sample, image = self._augment(sample, image, rng)
        if self.sample_noise:
            sample["noise"] = rng.standard_normal(sample["action"].shape, dtype=np.float32)  # x0 (T, 10)
            sample["noise_times"] = rng.random(3, dtype=np.float32)  # the method's uniforms (generative.py)
        sample["robot0_eye_in_hand_image"] = np.ascontiguousarray(image.transpose(0, 3, 1, 2))
        if self.head_image:  # (To, 3, H, W) in [0, 1], not augmented
            head = self._window(d, "head_image", t, To).astype(np.float32) / 255.0
            sample["head_image"] = np.ascontiguousarray(head.transpose(0, 3, 1, 2))
        return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in sample.items()}

    def _augment(self, s: dict, image: np.ndarray, rng: np.random.Generator):
        """Yaw about the robot base (world z through the origin, the base: envs/twin.py), applied to cloud, proprio
        and actions alike, as if the scene stood elsewhere around the robot: the base stays where the policy
        takes it to be (Normalizer.observation); a random crop (crop x crop pixels, no resizing) of the wrist
        image: the policy centre-crops every larger image to the same size (E3FlowConfig.image_crop), so the
        image scale is the same at training and test."""
        R = _rot_z(rng.uniform(-self.max_yaw, self.max_yaw))
        s["point_cloud"][..., :3] = s["point_cloud"][..., :3] @ R.T
        s["robot0_eef_pos"] = s["robot0_eef_pos"] @ R.T
        half = math.atan2(R[1, 0], R[0, 0]) / 2
        qz = np.array([0, 0, math.sin(half), math.cos(half)], np.float32)
        s["robot0_eef_quat"] = _quat_mul_xyzw(np.broadcast_to(qz, s["robot0_eef_quat"].shape), s["robot0_eef_quat"])
        a = s["action"]
        a[:, :3] = a[:, :3] @ R.T
        a[:, 3:6] = a[:, 3:6] @ R.T
        a[:, 6:9] = a[:, 6:9] @ R.T
        H, W = image.shape[1:3]
        y0, x0 = rng.integers(0, H - self.crop + 1), rng.integers(0, W - self.crop + 1)
        return s, image[:, y0: y0 + self.crop, x0: x0 + self.crop]

    def event_windows(self, lead: int, min_change: float = 0.01) -> list[tuple[int, int]]:
        """(window index, executed step) per change of a demo's gripper command by more than ``min_change`` (m): a
        grasp or a release, where a pick or a place is decided. The window's last observation is ``lead`` steps
        before the change; its executed step lead - 1 commands the last pose before it. Changes fewer than
        ``lead`` steps into a demo are left out."""
        where = {key: i for i, key in enumerate(self.index)}
        out = []
        for d, T in enumerate(self.lengths):
            grip = self._window(d, "action", 0, T)[:, ACTION_PARTS["gripper"].start]
            for change in np.flatnonzero(np.abs(np.diff(grip)) > min_change) + 1:
                last_obs = int(change) - lead
                if last_obs >= 0:
                    out.append((where[(d, last_obs - (self.n_obs_steps - 1))], lead - 1))
        return out

    def normalizer_stats(self) -> dict:
        """Everything Normalizer.fit needs, from this split's samples (cloud subsampled to keep it light)."""
        n = len(self)
        pick = np.linspace(0, n - 1, min(n, 512)).astype(int)
        samples = [self[int(i)] for i in pick]
        stack = lambda k: torch.stack([s[k] for s in samples])
        return dict(point_cloud=stack("point_cloud")[:, :, ::8], eef_pos=stack("robot0_eef_pos"),
                    gripper=stack("robot0_gripper_qpos"), action=stack("action"),
                    image=stack("robot0_eye_in_hand_image"))
