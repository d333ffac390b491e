# Highest-return trajectories of other tasks, for families whose tasks share one reward (SPEC §4).
relabel:
  name: return
  cache_size: 500             # recent trajectories over all train tasks the top-k is taken from
  top_k: 5                    # trajectories transferred to each train task per iteration
