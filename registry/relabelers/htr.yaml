# Hindsight Task Relabelling, single-episode relabelling, for goal families (SPEC §4).
relabel:
  name: htr
  cache_size: 500             # recent trajectories over all train tasks the pool is drawn from
  relabel_prob: 0.5           # read by the base: chance a meta-batch slot is a hindsight task
  pool_size: 64               # hindsight episodes built per iteration
  goal_from: final            # final: goal of the last reached state | random: of any reached state
