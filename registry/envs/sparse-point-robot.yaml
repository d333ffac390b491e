# oyster's sparse-point-robot.json
env:
  name: sparse-point-robot
  n_train_tasks: 80
  n_test_tasks: 20
  task_seed: 1337
  goal_radius: 0.2
bases:
  pearl:
    num_initial_steps: 200
    num_tasks_sample: 10
    num_steps_prior: 100
    num_steps_posterior: 900
    num_extra_rl_steps_posterior: 0
    num_train_steps_per_itr: 1000
    num_steps_per_eval: 400
    embedding_batch_size: 1024
    discount: 0.9
    reward_scale: 100.0
    kl_lambda: 1.0
    num_exp_traj_eval: 5
