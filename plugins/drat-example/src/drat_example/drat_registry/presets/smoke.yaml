# example-line's part of `--preset smoke` (seconds per run, for tests), applied after drat's
# own smoke preset; the `sac` base's sizes for it (drat's smoke preset sizes only its own
# bases)
envs:
  example-line:
    bases:
      sac:
        hidden: [32, 32]
        meta_batch: 4
        batch_size: 32
        num_initial_episodes: 1
        num_tasks_sample: 2
        num_train_steps_per_itr: 5
        num_evals: 1
        transfer:
          batch_size: 8
          dynamics_hidden: [32, 32]
          dynamics_train_steps: 5
          dynamics_batch_size: 32
