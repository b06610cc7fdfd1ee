# The previous default's cost weights (until commit 53299bb): quadratic position costs only,
# no distance term in V^f, and the terminal controller's stage position pull at 10x the
# learning MPC's.  For A/B runs against the default, e.g.
#   python scripts/evaluate_theta.py --config configs/quadratic_costs.yaml --seeds 0 1
theta:
  state_weights: [[1.0e-2, 1.0e-2, 0.0, 1.0e-4, 1.0e-4, 1.0e-4], [1.0e-3, 1.0e-3, 0.0, 1.0e-5, 1.0e-5, 1.0e-5], [1.0e-3, 1.0e-3, 0.0, 1.0e-5, 1.0e-5, 1.0e-5]]
  terminal_weights: [[1.0e-1, 1.0e-1, 0.0, 1.0e-2, 1.0e-2, 1.0e-2], [1.0e-2, 1.0e-2, 0.0, 1.0e-3, 1.0e-3, 1.0e-3], [1.0e-2, 1.0e-2, 0.0, 1.0e-3, 1.0e-3, 1.0e-3]]
  terminal_distance_weights: [0.0, 0.0, 0.0]
trainer:
  terminal_position_weights: [0.1, 0.01, 0.01]
