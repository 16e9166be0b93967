"""SAPIEN rendering on a CPU-only machine: find the Vulkan driver and skip the slow first frame.

Two facts drive this module (measured, see README "Platform notes"):

1. SAPIEN needs a Vulkan device even for physics-only ManiSkill envs. Without a GPU, `scripts/setup.sh`
   installs Mesa's lavapipe into ``<venv>/vulkan`` (on Debian 12 from the distribution's backports suite,
   next to the system's libraries, not over them). :func:`ensure_vulkan_driver` points SAPIEN's Vulkan loader at
   it, so no user ever exports a variable by hand. It must run before SAPIEN creates its render device:
   ``import envs`` calls it first, and so does every entry point that renders (they import ``envs``).
2. The first frame of every process makes SAPIEN build a 512x512 split-sum BRDF table with a compute shader,
   which takes seconds to tens of seconds on lavapipe. We compute the same table once in numpy, cache it on
   disk, and hand it to every camera (:func:`install_brdf_lut`, :func:`patch_maniskill_cameras`).
"""

from __future__ import annotations

import ctypes
import os
import sys
from functools import lru_cache
from pathlib import Path

import numpy as np

from e3flow.files import atomic_write

#: Where ``scripts/setup.sh`` puts the private lavapipe driver (inside the virtual environment).
VULKAN_DIR = Path(sys.prefix) / "vulkan"
ICD_FILE = VULKAN_DIR / "lvp_icd.json"

BRDF_LUT_SIZE = 512
BRDF_LUT_SAMPLES = 1024
_LUT_VERSION = 1


def ensure_vulkan_driver() -> str | None:
    """Select the project's private CPU Vulkan driver when one is installed and the user chose none.

    Returns the ICD file now in use, or None when the system's own Vulkan setup is left alone (a GPU driver,
    Debian 13's stock lavapipe, or a ``VK_ICD_FILENAMES`` the user exported).
    """
    if os.environ.get("VK_ICD_FILENAMES") or os.environ.get("VK_DRIVER_FILES"):
        return os.environ.get("VK_ICD_FILENAMES") or os.environ.get("VK_DRIVER_FILES")
    if not ICD_FILE.is_file():
        return None
    # The backported lavapipe needs a newer libdrm than the system has. Loading ours first (global symbols)
    # makes the dynamic linker reuse it when the driver asks for libdrm.so.2, so LD_LIBRARY_PATH, which the
    # linker only reads at process start, is not needed.
    for lib in sorted(VULKAN_DIR.glob("lib*.so*")):
        if lib.name != "libvulkan_lvp.so":
            ctypes.CDLL(str(lib), mode=ctypes.RTLD_GLOBAL)
    os.environ["VK_ICD_FILENAMES"] = str(ICD_FILE)
    return str(ICD_FILE)


def _radical_inverse(i: np.ndarray) -> np.ndarray:
    """Van der Corput radical inverse in base 2 of uint32 ``i``, as float64 in [0, 1)."""
    b = i.astype(np.uint32)
    b = (b << np.uint32(16)) | (b >> np.uint32(16))
    b = ((b & np.uint32(0x55555555)) << np.uint32(1)) | ((b & np.uint32(0xAAAAAAAA)) >> np.uint32(1))
    b = ((b & np.uint32(0x33333333)) << np.uint32(2)) | ((b & np.uint32(0xCCCCCCCC)) >> np.uint32(2))
    b = ((b & np.uint32(0x0F0F0F0F)) << np.uint32(4)) | ((b & np.uint32(0xF0F0F0F0)) >> np.uint32(4))
    b = ((b & np.uint32(0x00FF00FF)) << np.uint32(8)) | ((b & np.uint32(0xFF00FF00)) >> np.uint32(8))
    return b.astype(np.float64) * 2.3283064365386963e-10


def compute_brdf_lut(size: int = BRDF_LUT_SIZE, samples: int = BRDF_LUT_SAMPLES) -> np.ndarray:
    """Split-sum GGX environment BRDF (Karis 2013), laid out as SAPIEN's shaders sample it.

    SAPIEN's gbuffer shaders read ``texture(samplerBRDFLUT, vec2(roughness, dotNV)).xy``: columns (u) are
    roughness, rows (v) are n.v, at texel centres. Channel 0 is the Fresnel scale, channel 1 the bias.

    Returns:
        (size, size, 4) float32 RGBA texture; channels 2 and 3 are 0 and 1.
    """
    centres = (np.arange(size, dtype=np.float64) + 0.5) / size
    n_dot_v = centres[:, None]  # rows
    alpha = (centres**2)[None, :]  # GGX alpha = roughness^2, columns
    k = alpha / 2.0  # Schlick-GGX k for image-based lighting
    v_x, v_z = np.sqrt(1.0 - n_dot_v**2), n_dot_v

    scale = np.zeros((size, size))
    bias = np.zeros((size, size))
    idx = np.arange(samples)
    xi1 = idx / samples
    xi2 = _radical_inverse(idx)
    for s in range(samples):
        # Importance-sample the GGX half vector; phi from xi1, cos(theta) from xi2.
        phi = 2.0 * np.pi * xi1[s]
        cos_t = np.sqrt((1.0 - xi2[s]) / (1.0 + (alpha**2 - 1.0) * xi2[s]))
        sin_t = np.sqrt(1.0 - cos_t**2)
        h_x, h_z = sin_t * np.cos(phi), cos_t  # h_y does not enter: v_y = 0 and l_z only needs h_z
        v_dot_h = v_x * h_x + v_z * h_z
        l_z = 2.0 * v_dot_h * h_z - v_z
        ok = l_z > 0.0
        n_dot_l = np.where(ok, l_z, 0.0)
        g = (n_dot_v / (n_dot_v * (1 - k) + k)) * (n_dot_l / (n_dot_l * (1 - k) + k))
        v_dot_h = np.maximum(v_dot_h, 0.0)
        g_vis = np.where(ok, g * v_dot_h / (h_z * n_dot_v), 0.0)
        fc = (1.0 - v_dot_h) ** 5
        scale += (1.0 - fc) * g_vis
        bias += fc * g_vis
    lut = np.zeros((size, size, 4), np.float32)
    lut[..., 0] = scale / samples
    lut[..., 1] = bias / samples
    lut[..., 3] = 1.0
    return lut


def _cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "e3flow"


@lru_cache(maxsize=1)
def brdf_lut() -> np.ndarray:
    """The BRDF table, computed once per machine (about 10 s) and cached atomically on disk."""
    path = _cache_dir() / f"brdf_lut_v{_LUT_VERSION}_{BRDF_LUT_SIZE}_{BRDF_LUT_SAMPLES}.npy"
    if path.is_file():
        try:
            lut = np.load(path)
            if lut.shape == (BRDF_LUT_SIZE, BRDF_LUT_SIZE, 4) and lut.dtype == np.float32:
                return lut
        except (OSError, ValueError):
            pass  # a damaged cache file is recomputed below
    lut = compute_brdf_lut()
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda f: np.save(f, lut), suffix=".tmp.npy")
    return lut


@lru_cache(maxsize=1)
def _brdf_texture():
    """One device texture per process, shared by every camera (a 4 MB upload, not one per camera)."""
    import sapien  # not at the top: this module selects the Vulkan driver, before SAPIEN is loaded

    return sapien.render.RenderTexture(brdf_lut(), 2, "r32g32b32a32sfloat", 1, "linear", "edge")


def install_brdf_lut(camera) -> None:
    """Give a ``sapien.render.RenderCameraComponent`` (already in a scene) the precomputed BRDF table."""
    camera.set_texture("BRDFLUT", _brdf_texture())


_patched = False


def patch_maniskill_cameras() -> None:
    """Make every camera ManiSkill adds (sensors and render cameras) use the precomputed BRDF table."""
    global _patched
    if _patched:
        return
    from mani_skill.envs.scene import ManiSkillScene  # not at the top: loads SAPIEN (see _brdf_texture)

    original = ManiSkillScene.add_camera

    def add_camera(self, *args, **kwargs):
        render_camera = original(self, *args, **kwargs)
        for cam in render_camera._render_cameras:
            install_brdf_lut(cam)
        return render_camera

    ManiSkillScene.add_camera = add_camera
    _patched = True
