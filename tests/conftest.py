"""Shared test setup: one torch thread per process (2-core machines), and the CPU Vulkan driver."""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

from envs.rendering import ensure_vulkan_driver  # noqa: E402

torch.set_num_threads(1)
ensure_vulkan_driver()
