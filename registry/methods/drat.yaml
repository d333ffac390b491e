# `--method drat`: AIR relabelling (top-return selection where the reward is shared) with
# the value target that `drat estimate` judged closest to the simulator's truth: `dr2`
# with `trace: retrace` (ours, beyond the paper: doubly robust in the policy and the
# dynamics, c_t = min(1, ρπ)). It was chosen on seeds 0–2 of the sparse family at the
# learned model, critic noise η = 0.1 and mismatch 3, and reported on seeds 3–5
# (docs/results.md, "Value targets against the truth"). The previous default, `drae-mb`,
# was chosen by training curves (experiment 1a); the paper's Algorithm 1 as stated is
# `--method drat-paper`.
method:
  relabel: air                 # for families whose tasks differ in reward
  relabel_shared_reward: return  # for families that share one reward (differ in dynamics only)
  target: dr2
settings:
  targets:
    dr2:
      trace: retrace
