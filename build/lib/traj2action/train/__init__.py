"""Training: configs and presets, the Accelerate loop, the schedule, resumable atomic checkpoints."""
