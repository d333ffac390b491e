env:            # keys of the family's Config
  name: point-robot
  backend: ""
  n_train_tasks: 80
  n_test_tasks: 20
  task_seed: 1337
bases:          # per-base refinements for this family, applied right after the base's own YAML
  pearl:        # oyster configs/point-robot.json (max_path_length 20)
    num_initial_steps: 200
    num_steps_prior: 200
    num_extra_rl_steps_posterior: 200
    num_train_steps_per_itr: 1000
    num_steps_per_eval: 60
    reward_scale: 100.0
    kl_lambda: 0.1
  maml:         # ProMP's sizes on a 20-step task: 20 tasks × 20 episodes per stage
    meta_batch: 20
    rollouts_per_task: 20
  # mql: no reference script for point robots; MqlConfig's defaults (the Walker script's)
