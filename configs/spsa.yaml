# The closed-loop cost's own gradient from the conservative start theta^h = 3 (docs/design.md,
# "Closed-loop gradient by paired rollouts"): each of 14 training missions is run twice, at
# theta +- c Delta (learning and exploration off; the same current, wind and start: common
# random numbers), and Adam steps on (J+ - J-) / (theta+ - theta-) per coordinate.  Two
# coordinates: one theta^h for every obstacle and scenario (+-1), and the nominal terminal
# distance weight c (+-5), the directions in which the oracle (scripts/oracle.py) finds J
# falling.  Every other value is the embedded default.
#   torchship-train --config configs/spsa.yaml --out runs/spsa
missions: 14
optimizer:
  name: adam
  lr: {theta_h: 0.3, terminal: 1.5}
  max_grad_norm: 300.0
exploration:
  kind: none
trainer:
  method: spsa
  spsa:
    perturbation: {theta_h: 1.0, terminal_cost.distance_weights: [5.0, 0.0, 0.0]}  # the default
