"""srwm-train: the training loop (Accelerate), checkpoints (LeRobot layout), validation metrics, acceptance.

    from srwm.train.checkpoint import load_policy     # what srwm-eval loads
    from srwm.train.loop import train                 # what srwm-train runs
"""
