"""What `train` and `eval` both read and write, below both of them: the outcome record schema
(``outcomes``: rollouts, validation rows, cost rows, run manifests; what srwm-tables reads) and
checkpoint files in LeRobot's layout (``checkpoint``). Nothing here imports a stage above it."""
