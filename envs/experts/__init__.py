"""Scripted experts with privileged object poses, acting through the policy's 10-D pose interface.

An expert is a generator of 10-D world-frame actions (10,) [position, rotation column 1, column 2, finger
opening]; ``run_expert`` steps the environment with them and reports success. The pieces, in ManiSkill's
motion-planning shape: ``geometry`` (rotations, tcp frames), ``planner`` (one ``Planner`` per episode: the IK,
the base matrix, the joint target, joint-space paths), ``grasps`` (grasp selection), ``skills``
(``pick_and_place``, the holding check, retries) and one module per task solution.
"""

from __future__ import annotations

import numpy as np

from envs.experts.assembly import assembly_expert
from envs.experts.bottle_place import bottle_place_expert
from envs.experts.planner import Planner
from envs.experts.stack_blocks import stack_blocks_expert
from envs.experts.storing_toys import storing_toys_expert

__all__ = ["EXPERTS", "Planner", "run_expert"]

EXPERTS = {"StackBlocks-v1": stack_blocks_expert, "StoringToys-v1": storing_toys_expert,
           "BottlePlace-v1": bottle_place_expert, "Assembly-v1": assembly_expert}


def run_expert(env, seed: int, on_step=None, perturb=None) -> tuple[bool, list[np.ndarray]]:
    """Reset with ``seed``, follow the task's expert; returns (success, the expert's actions (10,) each).
    ``on_step(obs, action)`` is called before each step; ``perturb(action)`` (e.g. noise.ExecutionNoise) gives the
    action executed instead of the expert's (the returned actions stay the expert's)."""
    obs, _ = env.reset(seed=seed)
    expert = EXPERTS[env.unwrapped.spec.id](env)
    actions, success = [], False
    for action in expert:
        if on_step is not None:
            on_step(obs, action)
        obs, _, terminated, truncated, info = env.step(action if perturb is None else perturb(action))
        actions.append(action)
        success = bool(info["success"][0])
        if success or bool(truncated):
            break
    return success, actions
