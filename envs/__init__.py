"""The task side: the PIPER digital twin as ManiSkill environments.

Importing ``envs`` selects the CPU Vulkan driver when the setup installed one, and gives every ManiSkill
camera the precomputed BRDF table (fast first frame), before anything creates a render device.
"""

from e3flow.rendering import ensure_vulkan_driver, patch_maniskill_cameras

ensure_vulkan_driver()
patch_maniskill_cameras()

from envs import piper  # noqa: E402,F401  (registers the ``piper`` agent)
from envs import tasks  # noqa: E402,F401  (registers StackBlocks-v1, ...)
