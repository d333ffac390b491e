# A run of a few minutes on 2 cores that visibly learns on point-robot (used by
# `make demo`); the other families get settings that fit a few minutes too (their own
# per-family step counts scaled down), which is enough to see a run through, not to learn.
run:
  iterations: 20
  eval_every: 4
  checkpoint_every: 10
  threads: 2
bases:
  pearl:
    net_size: 64       # small networks, many tasks per step: the most learning per second here
    meta_batch: 16
  mql:               # 64-wide networks, a short adaptation (uncalibrated; docs/results.md,
                     # "MQL beside PEARL, IST, HFR and DRaT")
    hidden_sizes: [64, 64]
    num_initial_steps: 200
    num_train_steps: 100
    num_evals: 1
    snap_iters: 10
    main_snap_iters: 30
    sample_mult: 2
  maml:              # a few minutes: 10 tasks × 10 episodes per stage
    meta_batch: 10
    rollouts_per_task: 10
    num_evals: 10
envs:
  point-robot:
    bases:
      pearl:
        num_train_steps_per_itr: 400
      mql:           # T = 20: 20 episodes (400 steps) and 200 TD3 steps an iteration
        num_initial_steps: 100
        num_tasks_sample: 20
        num_train_steps: 200
  sparse-point-robot:
    bases:
      pearl:
        num_train_steps_per_itr: 200
        num_steps_posterior: 300
        embedding_batch_size: 256
  point-robot-params:
    run:
      iterations: 10
    env:
      n_train_tasks: 20
      n_test_tasks: 5
    bases:
      pearl:
        num_initial_steps: 100
        num_tasks_sample: 5
        num_steps_prior: 50
        num_steps_posterior: 0
        num_extra_rl_steps_posterior: 50
        num_train_steps_per_itr: 100
        num_steps_per_eval: 100
        num_exp_traj_eval: 1
        embedding_batch_size: 64
      mql:
        num_initial_steps: 100
        num_tasks_sample: 5
        num_train_steps: 100
  point-robot-goal-params-sparse:
    run:
      iterations: 10
    env:
      n_train_tasks: 20
      n_test_tasks: 5
    bases:
      pearl:
        num_initial_steps: 100
        num_tasks_sample: 5
        num_steps_prior: 50
        num_steps_posterior: 0
        num_extra_rl_steps_posterior: 50
        num_train_steps_per_itr: 100
        num_steps_per_eval: 100
        num_exp_traj_eval: 1
        embedding_batch_size: 64
  hopper-params:
    run:
      iterations: 10
    env:
      n_train_tasks: 20
      n_test_tasks: 5
    bases:
      pearl:
        num_initial_steps: 400
        num_tasks_sample: 5
        num_steps_prior: 200
        num_steps_posterior: 0
        num_extra_rl_steps_posterior: 200
        num_train_steps_per_itr: 100
        num_steps_per_eval: 400
        num_exp_traj_eval: 1
        embedding_batch_size: 64
      mql:
        num_initial_steps: 400
        num_tasks_sample: 5
        num_train_steps: 100
  walker-params:
    run:
      iterations: 10
    env:
      n_train_tasks: 20
      n_test_tasks: 5
    bases:
      pearl:
        num_initial_steps: 400
        num_tasks_sample: 5
        num_steps_prior: 200
        num_steps_posterior: 0
        num_extra_rl_steps_posterior: 200
        num_train_steps_per_itr: 100
        num_steps_per_eval: 400
        num_exp_traj_eval: 1
        embedding_batch_size: 64
  ant-goal-params-sparse:
    run:
      iterations: 10
    env:
      n_train_tasks: 20
      n_test_tasks: 5
    bases:
      pearl:
        num_initial_steps: 400
        num_tasks_sample: 5
        num_steps_prior: 200
        num_steps_posterior: 0
        num_extra_rl_steps_posterior: 200
        num_train_steps_per_itr: 100
        num_steps_per_eval: 400
        num_exp_traj_eval: 1
        embedding_batch_size: 64
  humanoid-goal-params-sparse:
    run:
      iterations: 10
    env:
      n_train_tasks: 20
      n_test_tasks: 5
    bases:
      pearl:
        num_initial_steps: 400
        num_tasks_sample: 5
        num_steps_prior: 200
        num_steps_posterior: 0
        num_extra_rl_steps_posterior: 200
        num_train_steps_per_itr: 100
        num_steps_per_eval: 400
        num_exp_traj_eval: 1
        embedding_batch_size: 64
  dmc-walker-walk-params:
    run:
      iterations: 10
    env:
      n_train_tasks: 20
      n_test_tasks: 5
    bases:
      pearl:
        num_initial_steps: 400
        num_tasks_sample: 5
        num_steps_prior: 200
        num_steps_posterior: 0
        num_extra_rl_steps_posterior: 200
        num_train_steps_per_itr: 100
        num_steps_per_eval: 400
        num_exp_traj_eval: 1
        embedding_batch_size: 64
  dmc-cheetah-run-params:
    run:
      iterations: 10
    env:
      n_train_tasks: 20
      n_test_tasks: 5
    bases:
      pearl:
        num_initial_steps: 400
        num_tasks_sample: 5
        num_steps_prior: 200
        num_steps_posterior: 0
        num_extra_rl_steps_posterior: 200
        num_train_steps_per_itr: 100
        num_steps_per_eval: 400
        num_exp_traj_eval: 1
        embedding_batch_size: 64
