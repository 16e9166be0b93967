"""The task side: the PIPER digital twin as ManiSkill environments, its tasks, observation function, scripted
experts, demonstration collection, evaluation, and the MimicGen/robosuite bridge.

Importing ``envs`` selects the CPU Vulkan driver when the setup installed one, and gives every ManiSkill
camera the precomputed BRDF table (fast first frame), before anything creates a render device.
"""

from envs.rendering import ensure_vulkan_driver, patch_maniskill_cameras

ensure_vulkan_driver()
patch_maniskill_cameras()

#: task name (CLI, job, envs/collect.py) -> registered ManiSkill env id of the paper's four real-world tasks
TASK_ENVS = {"storing_toys": "StoringToys-v1", "bottle_place": "BottlePlace-v1", "stack_blocks": "StackBlocks-v1",
             "assembly": "Assembly-v1"}

from envs import piper  # noqa: E402,F401  (registers the ``piper`` agent)
from envs import tasks  # noqa: E402,F401  (registers StackBlocks-v1, ...)
