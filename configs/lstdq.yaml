# Second-order (LSTD) Q-learning from the default conservative tightening theta^h = 3: run E
# of docs/results.md (section "Second-order Q-learning from theta^h = 3").  Every other value is the embedded
# default (torchship-train --print-config).
#   torchship-train --config configs/lstdq.yaml --out runs/lstdq --seed 0
theta:
  theta_h: 3.0
optimizer:
  name: sgd
  lr: {theta_h: 0.1, terminal: 0.01}
  momentum: 0.0
  max_grad_norm: 50.0
  schedule: {every: missions, kind: constant, gamma: 1.0}
exploration:
  kind: gaussian
  sigma: [0.1, 0.3, 0.3]
  decay: 0.9995
trainer:
  method: lstdq
  lstd: {buffer_size: 1000, batch_size: 100, update_every: 10, ridge: 30.0, max_step_norm: 1.0}
