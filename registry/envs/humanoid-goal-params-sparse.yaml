env:            # keys of the family's Config
  name: humanoid-goal-params-sparse
  backend: ""
  n_train_tasks: 100
  n_test_tasks: 30
  task_seed: 1337
  log_scale_limit: 3.0
  goal_distance: 2.0
  goal_radius: 0.8
bases:          # per-base refinements for this family, applied right after the base's own YAML
  pearl:        # oyster configs/humanoid-dir.json
    num_initial_steps: 2000
    num_steps_prior: 400
    num_extra_rl_steps_posterior: 600
    num_train_steps_per_itr: 4000
    embedding_batch_size: 256
