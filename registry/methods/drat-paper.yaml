# `--method drat-paper`: DRaT as the paper's Algorithm 1 states it: AIR relabelling with the
# DRaE target and its literal dynamics weight (`drae`, kernel paper). On the simulators here
# that weight sits at its lower clip ρ_l for every transferred step (docs/results.md).
method:
  relabel: air                 # for families whose tasks differ in reward
  relabel_shared_reward: return  # for families that share one reward (differ in dynamics only)
  target: drae
# The paper's AIR (its complexity section): one candidate per training task and no pool,
# D_j rebuilt from that iteration's choices; PEARL's V(s, z) in the advantage tie-break
# and windows that fit inside their trajectory, as this method ran before
# (docs/design.md, "AIR as Generalized Hindsight runs it" and "Equal step coverage").
settings:
  relabelers:
    air:
      candidates: per_task
      pool_size: 0
      min_return: null
      start_value: v
  bases:
    pearl:
      transfer:                # the transfer settings when the base is pearl
        window_starts: inside
