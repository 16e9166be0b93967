"""The paper's four real-world tasks as ManiSkill environments (importing registers them)."""

from envs.tasks import stack_blocks  # noqa: F401
