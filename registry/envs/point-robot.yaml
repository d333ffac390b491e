# oyster's point-robot.json
env:
  name: point-robot
  n_train_tasks: 80
  n_test_tasks: 20
  task_seed: 1337
bases:
  pearl:
    num_initial_steps: 200
    num_steps_prior: 200
    num_extra_rl_steps_posterior: 200
    num_train_steps_per_itr: 1000
    num_steps_per_eval: 60
    reward_scale: 100.0
    kl_lambda: 0.1
