"""The paper's four real-world tasks as ManiSkill environments (importing registers them)."""

from envs.tasks import assembly, bottle_place, stack_blocks, storing_toys  # noqa: F401
