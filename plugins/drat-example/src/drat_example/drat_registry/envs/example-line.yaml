# example-line's own settings, shipped with the plugin (drat_cli.plugin_registry_yaml): they take
# the place drat's registry/envs/NAME.yaml has for a built-in family
env:
  n_train_tasks: 12
  n_test_tasks: 4
bases:
  pearl:          # T = 15: a few trajectories per task and short updates
    num_initial_steps: 60
    num_steps_prior: 30
    num_extra_rl_steps_posterior: 30
    num_train_steps_per_itr: 200
    num_steps_per_eval: 45
    reward_scale: 10.0
