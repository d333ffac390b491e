# `--method maml`: the maml base on its own pre-update data (no sample transfer).
method:
  base: maml
  relabel: none                 # for families whose tasks differ in reward
  relabel_shared_reward: none  # for families that share one reward (differ in dynamics only)
  target: td
