# `--method ist`: the relabeler and value target this method of the paper uses.
method:
  relabel: air                 # for families whose tasks differ in reward
  relabel_shared_reward: return  # for families that share one reward (differ in dynamics only)
  target: is
