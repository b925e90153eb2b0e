"""Training: pair sampler, augmentation, scan loading, multistage backprop, loop, checkpoints, DDP.

Nothing is imported here; use the modules (`training.loop.train`, `training.checkpoint.load_model`).
"""
