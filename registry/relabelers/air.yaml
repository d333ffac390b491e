# Approximate inverse-RL relabelling, Generalized Hindsight's percentile rule (SPEC §4).
relabel:
  name: air
  cache_size: 500             # recent trajectories over all train tasks candidates are ranked in
  candidates_per_task: 1      # most recent trajectories of each train task that are candidates
