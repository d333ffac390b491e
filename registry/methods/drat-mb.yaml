# `--method drat-mb` (ours, beyond the paper): DRaT's relabelling with the model-based DRaE
# target drae-mb, r_j + γ[V̄(ŝ'_j) + w_d (V_DR(s') − V̄(s'))] (docs/design.md).
method:
  relabel: air                 # for families whose tasks differ in reward
  relabel_shared_reward: return  # for families that share one reward (differ in dynamics only)
  target: drae-mb
