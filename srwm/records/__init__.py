"""What `train` and `eval` both read and write, below both of them: the outcome record schema
(``outcomes``: rollouts, validation rows, cost rows, run manifests; what srwm-tables reads) and
checkpoint files in LeRobot's layout (``checkpoint``), and the calibration file the repair rules read
(``calibration``: the evaluator's and the policy_rollout build's one reader). Nothing here imports a stage above it."""
