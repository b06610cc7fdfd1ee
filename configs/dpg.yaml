# Deterministic policy gradient from the conservative start theta^h = 3 (docs/design.md,
# "Policy gradient", run h): 20 missions, one update per 2 missions' learning phases, temporally
# correlated exploration, Adam on theta^h.  Every other value is the embedded default.
#   torchship-train --config configs/dpg.yaml --out runs/dpg
missions: 20
theta:
  theta_h: 3.0
  learn: [theta_h]
optimizer:
  name: adam
  lr: {theta_h: 0.15}
  max_grad_norm: null
  betas: [0.9, 0.999]
  schedule: {every: missions, kind: constant, gamma: 1.0}
exploration:
  kind: ou
  sigma: [0.3, 1.0, 1.0]
  time_constant: 2.0
trainer:
  method: dpg
  dpg: {batch_missions: 2, ridge: 1.0e-2, trace_decay: 1.0, features: [value]}
