env:            # keys of the family's Config
  name: hopper-params
  backend: ""
  n_train_tasks: 40
  n_test_tasks: 10
  task_seed: 1337
  log_scale_limit: 3.0
bases:          # per-base refinements for this family, applied right after the base's own YAML
  pearl:        # oyster configs/hopper_rand_params.json = walker_rand_params.json
    meta_batch: 10
    num_initial_steps: 2000
    num_steps_prior: 400
    num_extra_rl_steps_posterior: 600
    num_train_steps_per_itr: 4000
    num_evals: 2
    num_steps_per_eval: 600
    num_exp_traj_eval: 2
    embedding_batch_size: 100
    use_next_obs_in_context: true
    reward_scale: 5.0
  maml:         # T = 200 (terminations shorten most episodes): 20 of the 40 train tasks
    meta_batch: 20
    rollouts_per_task: 10
  # mql: the reference code has no hopper script; every mql setting is its Walker
  # (walker-rand-params) script's, i.e. MqlConfig's defaults (docs/design.md, "The MQL base")
