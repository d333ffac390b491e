# `--method hfr`: the relabeler and value target this method of the paper uses.
method:
  relabel: hfr                 # for families whose tasks differ in reward
  relabel_shared_reward: hfr  # for families that share one reward (differ in dynamics only)
  target: td
