# Seconds per run, for tests: tiny networks, one trajectory per collection phase.
run:
  iterations: 2
  checkpoint_every: 1
  threads: 1
env:
  n_train_tasks: 8
  n_test_tasks: 4
bases:
  pearl:
    net_size: 32
    net_depth: 2
    encoder_hidden: [32, 32]
    meta_batch: 4
    batch_size: 32
    embedding_batch_size: 16
    num_initial_steps: 1          # phases collect whole trajectories: 1 step means one trajectory
    num_tasks_sample: 2
    num_steps_prior: 1
    num_steps_posterior: 0
    num_extra_rl_steps_posterior: 1
    num_train_steps_per_itr: 3
    num_evals: 1
    num_steps_per_eval: 1
    num_exp_traj_eval: 1
    transfer:                     # pearl's transfer settings
      batch_size: 8
      dynamics_hidden: [32, 32]
      dynamics_train_steps: 5
      dynamics_batch_size: 32
  maml:
    hidden_sizes: [16, 16]
    meta_batch: 3
    rollouts_per_task: 2
    ppo_epochs: 2
    cg_iters: 3
    max_backtracks: 3
    num_evals: 2
    transfer:
      batch_size: 8
      dynamics_hidden: [32, 32]
      dynamics_train_steps: 5
      dynamics_batch_size: 32
  mql:
    hidden_sizes: [32, 32]
    context_hidden: 8
    history_length: 4
    batch_size: 32
    num_initial_steps: 20
    num_tasks_sample: 2
    num_train_steps: 6
    num_evals: 1
    snapshot_size: 200
    snap_iters: 2
    main_snap_iters: 3
    sample_mult: 2
