"""Training: losses, the trainer, run directories, warm starts, distributed helpers."""
