# example-line's part of `--preset quick`, applied after drat's own quick preset; a
# plugin's preset file holds only `envs:` sections of its own families
envs:
  example-line:
    run:
      iterations: 10
    bases:
      pearl:
        num_train_steps_per_itr: 100
