# `--method pearl`: the relabeler and value target this method of the paper uses.
method:
  relabel: none                 # for families whose tasks differ in reward
  relabel_shared_reward: none  # for families that share one reward (differ in dynamics only)
  target: td
