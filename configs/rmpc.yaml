# The paper's RMPC: the learning MPC predicts without a model of the ocean current, which it
# meets by its tightening alone (the terminal controller still uses the estimated current to
# bring the ship onto the target).  Starts at theta^h = 1; RL adjusts the tightening and the
# terminal weights.
#   torchship-train --config configs/rmpc.yaml --out runs/rmpc
theta:
  theta_h: 1.0
trainer:
  observe_in_learning: false
