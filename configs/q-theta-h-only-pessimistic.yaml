# As configs/q-theta-h-only.yaml with the failure scenarios' terminal distance weights raised
# 1 -> 10 (a more pessimistic scenario tree): the TD errors' bias changes sign and theta^h falls
# to 0 (docs/results.md).
#   torchship-train --config configs/q-theta-h-only-pessimistic.yaml --out runs/q-theta-h-only-pessimistic
theta:
  learn: [theta_h]
  terminal_distance_weights: [10.0, 10.0, 10.0]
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
