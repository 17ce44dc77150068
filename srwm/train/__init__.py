"""srwm-train: the training loop (Accelerate), validation metrics, acceptance (checkpoint files: srwm.records).

    from srwm.train.loop import train                 # what srwm-train runs
"""
