"""Deployment: action chunks -> IK -> jerk-limited joint trajectories -> the PIPER (or its twin)."""
