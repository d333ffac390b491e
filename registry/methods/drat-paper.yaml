# `--method drat-paper`: DRaT as the paper's Algorithm 1 states it: AIR relabelling with the
# DRaE target and its literal dynamics weight (`drae`, kernel paper). On the simulators here
# that weight sits at its lower clip ρ_l for every transferred step (docs/results.md).
method:
  relabel: air                 # for families whose tasks differ in reward
  relabel_shared_reward: return  # for families that share one reward (differ in dynamics only)
  target: drae
