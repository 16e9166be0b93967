"""E3Flow: an SE(3)-equivariant visuomotor policy trained by rectified flow.

The policy library. The task side (the PIPER twin in ``envs``, deployment in ``deploy``) builds on it.
"""

__version__ = "0.1.0"
