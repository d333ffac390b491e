# `--method maml-drat` (ours, beyond the paper): DRaT's relabelling and DRaE targets in the
# maml base's inner step: D_j from the meta-batch's pre-update episodes, their advantages
# y_t − V̂_j(s_t), y_t = r_j + γ w_d V_DR(s_{t+1}), the task's baseline as V̂ (docs/design.md).
method:
  base: maml
  relabel: air                 # for families whose tasks differ in reward
  relabel_shared_reward: return  # for families that share one reward (differ in dynamics only)
  target: drae
