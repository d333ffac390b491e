# `--method mql`: the mql base (MQL, Fakoor et al. 2020) on its own data; it transfers only
# when it adapts, under its classifier's propensity weights (docs/design.md).
method:
  base: mql
  relabel: none                 # for families whose tasks differ in reward
  relabel_shared_reward: none  # for families that share one reward (differ in dynamics only)
  target: td
