"""E3Flow: an SE(3)-equivariant visuomotor policy trained by rectified flow.

The policy library, on top of ``contract`` (observation keys, the 10-D action, rotations). It imports no simulator,
task or robot backend: the task side (the PIPER twin in ``envs``), deployment (``deploy``) and the applications
(``apps``: the ``e3flow`` command) build on it (the layers: tests/test_layers.py).
"""

__version__ = "0.1.0"

from e3flow.config import E3FlowConfig  # noqa: E402
from e3flow.policy import E3FlowPolicy  # noqa: E402

__all__ = ["E3FlowConfig", "E3FlowPolicy", "__version__"]
