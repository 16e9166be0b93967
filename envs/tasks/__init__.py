"""The paper's four real-world tasks as ManiSkill environments (importing registers them)."""

from envs.tasks import assembly, bottle_place, stack_blocks, storing_toys  # noqa: F401

#: raised whenever a scene's objects or physics change (2: a lower, wider toy that cannot tumble off a 60 deg
#: board, dynamic friction 2.0 like the static), so a dataset, and an interrupted collection, says which scenes
#: its episodes come from
TASKS_REVISION = 2
