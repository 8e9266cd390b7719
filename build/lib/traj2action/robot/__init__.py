"""Robot side: interfaces, the one control loop, safety limits, gripper hysteresis, recording, backends.

Hardware backends (``franka``, ``cameras``, ``spacemouse``) import their vendor packages only when built.
"""
