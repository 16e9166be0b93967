"""E3Flow: an SE(3)-equivariant visuomotor policy trained by rectified flow.

The policy library. The task side (the PIPER twin in ``envs``, deployment in ``deploy``) builds on it.
"""

__version__ = "0.1.0"

from e3flow.config import E3FlowConfig  # noqa: E402
from e3flow.policy import E3FlowPolicy  # noqa: E402

__all__ = ["E3FlowConfig", "E3FlowPolicy", "__version__"]
