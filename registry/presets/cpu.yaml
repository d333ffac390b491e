# The CPU-scale comparison of docs/results.md: one run takes at most ~8 minutes on 2 cores
# (about half that with --jobs 2 on a 2-core machine). Smaller networks, fewer tasks and
# iterations than the paper; the method-specific settings are the methods' own.
run:
  iterations: 24
  eval_every: 3
  checkpoint_every: 10
env:
  n_train_tasks: 40
  n_test_tasks: 10
base:
  net_size: 64
  encoder_hidden: [64, 64, 64]
  meta_batch: 8
  batch_size: 128
  num_train_steps_per_itr: 250
  num_evals: 1
  transfer_batch_size: 32
  dynamics_hidden: [64, 64]
  dynamics_train_steps: 50
  dynamics_batch_size: 128
envs:
  point-robot-params:
    base:
      num_initial_steps: 250
      num_steps_prior: 250
      num_extra_rl_steps_posterior: 250
  point-robot-goal-params-sparse:
    base:
      num_initial_steps: 250
      num_tasks_sample: 5
      num_steps_prior: 150
      num_steps_posterior: 600
      embedding_batch_size: 256
      num_steps_per_eval: 500
