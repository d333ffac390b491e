env:            # keys of the family's Config
  name: sparse-point-robot
  backend: ""
  n_train_tasks: 80
  n_test_tasks: 20
  task_seed: 1337
  goal_radius: 0.2
relabelers:     # per-relabeler refinements for this family, applied right after the relabeler's YAML
  air:          # a candidate that reaches no goal under its chosen task (return 0) is not
                # transferred: a sparse target learns nothing from it (docs/design.md)
    min_return: 0.0
bases:          # per-base refinements for this family, applied right after the base's own YAML
  pearl:        # oyster configs/sparse-point-robot.json (max_path_length 20)
    num_initial_steps: 200
    num_tasks_sample: 10
    num_steps_prior: 100
    num_steps_posterior: 900
    num_extra_rl_steps_posterior: 0
    num_train_steps_per_itr: 1000
    num_steps_per_eval: 400
    num_exp_traj_eval: 5
    embedding_batch_size: 1024
    discount: 0.9
    reward_scale: 100.0
    kl_lambda: 1.0
