"""Training: demos, the jitted train step, checkpoints, evaluation sweeps (`python -m cpjax.train`)."""
