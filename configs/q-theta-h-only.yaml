# Q-learning of theta^h alone at a rate that lets it move (alpha = 1e-2): theta^h follows the
# sign of the TD errors' bias where the tightened constraints are active (docs/results.md).
#   torchship-train --config configs/q-theta-h-only.yaml --out runs/q-theta-h-only
theta:
  learn: [theta_h]
optimizer:
  name: sgd
  lr: {theta_h: 1.0e-2}
  momentum: 0.0
  max_grad_norm: 50.0
  schedule: {every: missions, kind: constant, gamma: 1.0}
exploration:
  kind: gaussian
  sigma: [0.1, 0.3, 0.3]
  decay: 0.9995
trainer:
  method: q
