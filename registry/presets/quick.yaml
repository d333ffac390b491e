# A run of about 3 minutes on 2 cores that visibly learns (used by `make demo`).
run:
  iterations: 20
  eval_every: 4
  checkpoint_every: 10
  threads: 2
base:
  net_size: 128
  meta_batch: 8
envs:
  point-robot:
    base:
      num_train_steps_per_itr: 400
