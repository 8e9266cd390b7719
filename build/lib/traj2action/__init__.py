"""Traj2Action: robot manipulation from human hand demonstrations, unified as 3D endpoint trajectories."""

__version__ = "0.1.0"
