# A quick smoke run of the whole pipeline (~1-2 min on 2 cores): short horizon, 2 short
# missions, 1 evaluation mission.  Every other value is the embedded default
# (torchship-train --print-config).
#   torchship-train --config configs/quick.yaml --out runs/quick
missions: 2
mission:
  time_limit: 20.0
mpc:
  horizon: 8
evaluation:
  missions: 1
