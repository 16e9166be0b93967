"""Writing demonstration files: episodes saved one by one as parts, then one robomimic-layout hdf5 file.

    check_output_path(out)                       # fail before any work when OUT cannot be written
    with output_lock(out):                       # OUT.lock: one writer per OUT
        atomic_savez(out.parts / "x.npz", actions=..., point_cloud=..., **{"rig/t": ...})   # one finished episode
        write_dataset(out, [(attrs, part), ...], attempts, env_args)                         # OUT, whole or not at all

One implementation for every writer: envs/collect.py (scripted demos on the twin), envs/mimicgen.py (converted
MimicGen demos), deploy/record.py (teleoperated demos on the real rig) and deploy/run_piper.py --record (the
policy's own episodes). A part (.npz) holds ``actions`` (T, 10), the observation keys (contract.observation's
OBS_KEYS and any OPTIONAL_KEYS, T first), and, under names with a ``/`` (``rig/t_camera``, ``rollout/chunks``), any
further per-episode arrays, written verbatim into the demo's group; other names (``success``, ``steps``) stay in
the part. A part is written atomically, so a crash loses at most the episode in progress.

Layout: ``data`` attrs env_args (JSON), total, num_attempts; ``data/demo_i`` attrs (the caller's) and num_samples;
``data/demo_i/actions`` (T, 10) float32; ``data/demo_i/obs/<key>`` (images uint8, the rest float32, lzf);
``mask/train``, ``mask/valid`` (about 10% held out, at least one of two or more) and any extra masks.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from pathlib import Path

import h5py
import numpy as np

from contract.observation import IMAGE_KEYS, OBS_KEYS, OPTIONAL_KEYS
from e3flow.errors import UserError
from e3flow.files import atomic_write


def check_output_path(path: Path) -> None:
    """Fail before any work when the output cannot be written."""
    if path.is_dir():
        raise UserError(f"--out {path}: is a folder; name the .hdf5 file to write")
    parent = path.resolve().parent
    if parent.exists() and not parent.is_dir():
        raise UserError(f"--out {path}: cannot create folder {parent}: a file is in the way")
    if not parent.exists():
        try:
            parent.mkdir(parents=True)
        except OSError as e:
            raise UserError(f"--out {path}: cannot create folder {parent}: {e.strerror}")
    if not os.access(parent, os.W_OK):
        raise UserError(f"--out {path}: folder {parent} is not writable")


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, another user's
        return True
    return True


@contextlib.contextmanager
def output_lock(out: Path):
    """OUT.lock holds the pid of the run writing OUT and its parts: a second run on the same OUT stops; a lock
    left by a process that is gone (killed) is taken over."""
    lock = out.with_name(out.name + ".lock")
    for _ in range(2):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            break
        except FileExistsError:
            text = lock.read_text().strip() if lock.exists() else ""
            if text.isdigit() and _pid_alive(int(text)):
                raise UserError(f"{lock}: another run (pid {text}) is writing {out}; wait for it to finish, or "
                                f"remove the lock if pid {text} is no collect or recording run")
            lock.unlink(missing_ok=True)  # stale
    else:
        raise UserError(f"{lock}: another run keeps taking the lock on {out}")
    with os.fdopen(fd, "w") as f:
        f.write(str(os.getpid()))
    try:
        yield
    finally:
        lock.unlink(missing_ok=True)


def atomic_savez(path: Path, **arrays) -> None:
    atomic_write(path, lambda f: np.savez(f, **arrays), suffix=".tmp.npz")


def write_dataset(out: Path, episodes: list[tuple[dict, Path]], attempts: int, meta: dict,
                  train_valid: list[int] | None = None, masks: dict[str, list[int]] | None = None) -> None:
    """Assemble episodes [(demo attrs, part .npz)] into OUT (temporary file, then rename). ``train_valid``: the
    episodes split into mask/train and mask/valid (default: all); ``masks``: further masks, name -> episodes."""
    use = list(range(len(episodes))) if train_valid is None else list(train_valid)

    def write(tmp: str) -> None:
        with h5py.File(tmp, "w") as f:
            data = f.create_group("data")
            total = 0
            for i, (attrs, part) in enumerate(episodes):
                with np.load(part) as z:
                    g = data.create_group(f"demo_{i}")
                    for k, v in attrs.items():
                        g.attrs[k] = v
                    g.attrs["num_samples"] = len(z["actions"])
                    g.create_dataset("actions", data=z["actions"].astype(np.float32))
                    for k in (*OBS_KEYS, *(k for k in OPTIONAL_KEYS if k in z.files)):
                        arr = z[k].astype(np.uint8 if k in IMAGE_KEYS else np.float32)
                        g.create_dataset(f"obs/{k}", data=arr, compression="lzf", chunks=True)
                    for k in (k for k in z.files if "/" in k):  # the writer's own per-episode arrays
                        g.create_dataset(k, data=z[k])
                    total += len(z["actions"])
            data.attrs["env_args"] = json.dumps(meta)
            data.attrs["total"], data.attrs["num_attempts"] = total, attempts
            names = [f"demo_{i}" for i in use]
            n_valid = max(1, round(0.1 * len(names))) if len(names) > 1 else 0
            f.create_dataset("mask/train", data=np.array(names[: len(names) - n_valid], dtype="S"))
            f.create_dataset("mask/valid", data=np.array(names[len(names) - n_valid:], dtype="S"))
            for name, idx in (masks or {}).items():
                f.create_dataset(f"mask/{name}", data=np.array([f"demo_{i}" for i in idx], dtype="S"))

    atomic_write(out, write)


class EpisodeParts:
    """OUT.parts/ of an episode-by-episode writer (deploy/record.py, deploy/run_piper.py --record): settings.json
    and episode_NNNN.npz in the order the episodes finished, each with its demo attrs (JSON, key ``attrs``).

    A folder left by a run that stopped is continued by a run with the same ``settings`` and refused (one line)
    under other settings; ``write`` assembles OUT from every part and removes the folder."""

    def __init__(self, out: Path, settings: dict):
        self.out, self.dir = Path(out), Path(out).with_name(Path(out).name + ".parts")
        meta = self.dir / "settings.json"
        if meta.is_file():
            old = json.loads(meta.read_text())
            if old != settings:
                raise UserError(f"{self.dir} holds an unfinished recording with other settings {old}; finish it "
                                f"with those settings (its episodes are kept), or remove the folder")
        self.dir.mkdir(parents=True, exist_ok=True)
        meta.write_text(json.dumps(settings))

    def finished(self) -> list[Path]:
        return sorted(p for p in self.dir.glob("episode_*.npz") if not p.name.endswith(".tmp.npz"))

    def episodes(self) -> list[tuple[dict, Path]]:
        out = []
        for p in self.finished():
            with np.load(p) as z:
                out.append((json.loads(str(z["attrs"])), p))
        return out

    def save(self, attrs: dict, **arrays) -> Path:
        """One finished episode (actions, observation keys, ``group/name`` arrays), written atomically."""
        path = self.dir / f"episode_{len(self.finished()):04d}.npz"
        atomic_savez(path, attrs=np.array(json.dumps(attrs)), **arrays)
        return path

    def adopt(self, existing: Path) -> int:
        """Continue an existing file: its demos become the first parts (once; they are in OUT again by ``write``).
        Returns how many were taken."""
        if self.finished():
            return 0
        with h5py.File(existing, "r") as f:
            names = sorted(f["data"], key=lambda n: int(n.split("_")[-1]))
            for name in names:
                g = f["data"][name]
                self.save({k: _json_value(v) for k, v in g.attrs.items() if k != "num_samples"}, **_arrays(g))
        return len(names)

    def write(self, meta: dict, attempts: int | None = None) -> int:
        """OUT from every part (mask/train and mask/valid: the successful episodes; mask/success, mask/failure),
        then the folder is removed. Returns the number of episodes (none: no OUT is written)."""
        episodes = self.episodes()
        if episodes:
            ok = [i for i, (a, _) in enumerate(episodes) if a.get("success")]
            write_dataset(self.out, episodes, len(episodes) if attempts is None else attempts, meta, train_valid=ok,
                          masks={"success": ok, "failure": [i for i in range(len(episodes)) if i not in ok]})
        shutil.rmtree(self.dir)
        return len(episodes)


def _arrays(group) -> dict:
    """A demo group's datasets under their part names (``obs/`` dropped from the observation keys)."""
    out = {}

    def take(key, obj):
        if isinstance(obj, h5py.Dataset):
            out[key[len("obs/"):] if key.startswith("obs/") else key] = obj[()]

    group.visititems(take)
    return out


def _json_value(v):
    return v.tolist() if isinstance(v, np.ndarray) else v.item() if isinstance(v, np.generic) else v
