"""The AgileX PIPER description (URDF authored from piper_sdk's published kinematics)."""

from pathlib import Path

PIPER_DIR = Path(__file__).resolve().parent
