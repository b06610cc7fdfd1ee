# The tuned start: theta^h = 1 (1.1-1.7 m of extra clearance on the obstacles' axes), near the
# best tightening of the evaluation missions (scripts/oracle.py), with the estimated current in
# the learning MPC as in the default.  Learning should keep it where it is.
#   torchship-train --config configs/tuned.yaml --out runs/tuned
theta:
  theta_h: 1.0
