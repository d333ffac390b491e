env:            # keys of the family's Config
  name: ant-goal-params-sparse
  backend: ""
  n_train_tasks: 100
  n_test_tasks: 30
  task_seed: 1337
  log_scale_limit: 3.0
  goal_distance: 2.0
  goal_radius: 0.8
relabelers:     # per-relabeler refinements for this family, applied right after the relabeler's YAML
  air:          # a candidate that reaches no goal under its chosen task (return 0) is not
                # transferred: a sparse target learns nothing from it (docs/design.md)
    min_return: 0.0
bases:          # per-base refinements for this family, applied right after the base's own YAML
  pearl:        # oyster configs/ant-goal.json
    meta_batch: 10
    num_initial_steps: 2000
    num_steps_prior: 400
    num_extra_rl_steps_posterior: 600
    num_train_steps_per_itr: 4000
    num_evals: 1
    num_steps_per_eval: 600
    num_exp_traj_eval: 2
    embedding_batch_size: 256
    kl_lambda: 1.0
