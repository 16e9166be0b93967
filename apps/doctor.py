"""``e3flow doctor``: prove this machine can run the project, with numbers."""

from __future__ import annotations

import json
import time
from pathlib import Path

# envs first: importing it selects the Vulkan driver (ensure_vulkan_driver) before SAPIEN is loaded
from envs.rendering import ensure_vulkan_driver, patch_maniskill_cameras  # noqa: I001

import cv2  # noqa: E402
import gymnasium as gym  # noqa: E402
import mani_skill.envs  # noqa: E402,F401  (registers the envs)
import numpy as np  # noqa: E402
import sapien  # noqa: E402
import torch  # noqa: E402


def run_doctor(out_dir: str) -> int:
    icd = ensure_vulkan_driver()  # the driver in use (selected when envs was imported)
    patch_maniskill_cameras()
    report = {
        "torch": torch.__version__,
        "cuda": torch.cuda.is_available(),
        "sapien": sapien.__version__,
        "vulkan_icd": icd or "system default",
    }
    t0 = time.perf_counter()
    env = gym.make("PickCube-v1", obs_mode="rgb+depth+segmentation")
    obs, _ = env.reset(seed=0)
    report["first_frame_s"] = round(time.perf_counter() - t0, 3)
    rgb = obs["sensor_data"]["base_camera"]["rgb"][0].cpu().numpy()
    depth_mm = obs["sensor_data"]["base_camera"]["depth"][0, ..., 0].cpu().numpy()
    env.close()
    report["rgb_std"] = round(float(rgb.std()), 2)
    report["depth_valid_fraction"] = round(float((depth_mm > 0).mean()), 3)

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out / "pickcube_rgb.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    (out / "report.json").write_text(json.dumps(report, indent=2))
    print(json.dumps(report, indent=2))
    ok = report["rgb_std"] > 1.0 and report["depth_valid_fraction"] > 0.5 and np.isfinite(depth_mm).all()
    print(f"wrote {out / 'pickcube_rgb.png'}; {'OK' if ok else 'FAILED: the frame is blank'}")
    return 0 if ok else 1
