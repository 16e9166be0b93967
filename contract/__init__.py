"""The contract between the policy, the task side and the hardware side: what an observation holds, what an action
is, and the rotation maths both use. numpy and torch only; every other package builds on it.

- :mod:`contract.observation`: ``OBS_KEYS``, the per-step policy input (:func:`to_policy_obs`) and the
  observation history the policy is fed (:class:`ObservationHistory`);
- :mod:`contract.actions`: ``ACTION_DIM`` = 10 [position, rotation column 1, column 2, gripper] and its
  conversions to and from 4x4 poses;
- :mod:`contract.rotations`: quaternions (xyzw) <-> rotation matrices, in torch and numpy; rotations about x, y, z.
"""
