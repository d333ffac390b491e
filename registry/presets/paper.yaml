# The plugins' defaults (their Config dataclasses), oyster's settings per family
# (registry/envs) and 500 iterations.
run:
  iterations: 500
