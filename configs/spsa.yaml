# The closed-loop cost's own gradient from the conservative start theta^h = 3 (docs/design.md,
# "Closed-loop gradient by paired rollouts"): each of 28 training missions is run twice, at
# theta +- c_k Delta (learning and exploration off; the same current, wind and start: common
# random numbers), and Adam steps on (J+ - J-) / (theta+ - theta-) per coordinate.  Two
# coordinates: one theta^h for every obstacle and scenario (c = 1), and the nominal terminal
# distance weight (c = 5), the directions in which the oracle (scripts/oracle.py) finds J
# falling; the k-th pair's perturbation is c / (k + 1)^0.3 (0.37 c at the last).  Adam's first
# moment decays by 0.5 a pair: with 0.9 a few outlying pairs (a stalled rollout) set the
# direction for ten more.  Every other value is the embedded default.
#   torchship-train --config configs/spsa.yaml --out runs/spsa
missions: 28
optimizer:
  name: adam
  lr: {theta_h: 0.3, terminal: 1.5}
  betas: [0.5, 0.999]
  max_grad_norm: 300.0
  schedule: {every: missions, kind: constant, gamma: 1.0}
exploration:
  kind: none
trainer:
  method: spsa
  spsa:
    perturbation: {theta_h: 1.0, terminal_cost.distance_weights: [5.0, 0.0, 0.0]}  # the default
    decay: 0.3
