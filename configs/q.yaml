# The paper's procedure: Q-learning, theta <- theta + alpha delta grad_theta Q (eq. Qlearning),
# from the conservative start theta^h = 3 over the paper's 7 missions, learning theta^h and the
# terminal weights with SGD, Gaussian exploration on the thrust.  docs/results.md shows what it
# does here and why it does not lower J.  Every other value is the embedded default.
#   torchship-train --config configs/q.yaml --out runs/q
optimizer:
  name: sgd
  lr: {theta_h: 1.0e-4, state_weights: 1.0e-5, terminal: 1.0e-4}
  momentum: 0.0
  max_grad_norm: 50.0
  schedule: {every: missions, kind: constant, gamma: 1.0}
exploration:
  kind: gaussian
  sigma: [0.1, 0.3, 0.3]
  decay: 0.9995
trainer:
  method: q
