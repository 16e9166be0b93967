"""The AgileX PIPER description (URDF authored from piper_sdk's published kinematics) and its named poses."""

from pathlib import Path

import numpy as np

PIPER_DIR = Path(__file__).resolve().parent

#: the ready pose, where the twin's episodes start and where the deploy loop parks: tcp 0.1 m above the base plane
#: at x = 0.3 m, the tool 3 deg off straight down (leaning outwards), fingers closing along world y. Straight down
#: there needs joint5 at 1.2171 rad, 2.9 mrad from its limit; 3 deg of lean keeps every joint >= 0.065 rad inside.
READY_QPOS = np.array([0.0, 1.5953, -1.1441, 0.0, 1.1546, 0.0])
#: all joints zero: the folded pose the firmware reports as home
ZERO_QPOS = np.zeros(6)
#: per-finger opening, m: fully open, and the command that closes with force (a little below touching, 0)
FINGER_OPEN = 0.035
FINGER_SQUEEZE = -0.005
