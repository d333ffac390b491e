env:            # keys of the family's Config
  name: point-robot-params
  backend: ""
  n_train_tasks: 80
  n_test_tasks: 20
  task_seed: 1337
  log_scale_limit: 3.0
bases:          # per-base refinements for this family, applied right after the base's own YAML
  pearl:        # oyster point-robot.json adapted to T = 50: step counts x 2.5 so each phase
                # holds as many trajectories as oyster's did at T = 20 (eval: 3 trajectories)
    num_initial_steps: 500
    num_steps_prior: 500
    num_extra_rl_steps_posterior: 500
    num_train_steps_per_itr: 1000
    num_steps_per_eval: 150
    reward_scale: 100.0
    kl_lambda: 0.1
  maml:         # T = 50 on MuJoCo: 20 tasks × 10 episodes per stage (10,000 steps)
    meta_batch: 20
    rollouts_per_task: 10
  # mql: no reference script for point robots; MqlConfig's defaults (the Walker script's)
