env:            # keys of the family's Config
  name: point-robot-goal-params-sparse
  backend: ""
  n_train_tasks: 80
  n_test_tasks: 20
  task_seed: 1337
  log_scale_limit: 3.0
  goal_radius: 0.2
relabelers:     # per-relabeler refinements for this family, applied right after the relabeler's YAML
  air:          # a candidate that reaches no goal under its chosen task (return 0) is not
                # transferred: a sparse target learns nothing from it (docs/design.md)
    min_return: 0.0
bases:          # per-base refinements for this family, applied right after the base's own YAML
  pearl:        # oyster sparse-point-robot.json adapted to T = 50: step counts x 2.5 (same
                # trajectory counts; eval 20 trajectories), discount 0.9 -> 0.96 so the
                # effective horizon 1/(1 - discount) scales with T as well
    num_initial_steps: 500
    num_tasks_sample: 10
    num_steps_prior: 250
    num_steps_posterior: 2250
    num_extra_rl_steps_posterior: 0
    num_train_steps_per_itr: 1000
    num_steps_per_eval: 1000
    num_exp_traj_eval: 5
    embedding_batch_size: 1024
    discount: 0.96
    reward_scale: 100.0
    kl_lambda: 1.0
  maml:         # T = 50 on MuJoCo: 20 tasks × 10 episodes per stage (10,000 steps)
    meta_batch: 20
    rollouts_per_task: 10
