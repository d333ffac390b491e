# `cpu` with a longer budget for the sparse family (docs/results.md, experiment 1b): every
# key of `cpu`, then these. One run: an estimated 16-20 minutes with --jobs 2 on 2 cores.
extends: cpu
envs:
  point-robot-goal-params-sparse:
    run:
      iterations: 120
