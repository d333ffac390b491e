# `--method drat`: AIR relabelling (top-return selection where the reward is shared) with
# this project's default DRaE target, `drae-mb` (ours, beyond the paper: a model-based
# correction, r_j + γ[V̄(ŝ'_j) + w_d (V_DR(s') − V̄(s'))], with the between-task kernel).
# It was chosen over the paper's literal weight and the other kernels on seeds 0–2 of the
# sparse family (docs/results.md, experiment 1a). The paper's Algorithm 1 as stated is
# `--method drat-paper`.
method:
  relabel: air                 # for families whose tasks differ in reward
  relabel_shared_reward: return  # for families that share one reward (differ in dynamics only)
  target: drae-mb
