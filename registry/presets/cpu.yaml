# The CPU-scale comparison of docs/results.md: one run takes at most ~8 minutes on 2 cores
# (3-6 minutes with --jobs 2 on a 2-core machine). Smaller networks, fewer tasks and
# iterations than the paper, and learning rates of 1e-3 instead of 3e-4 so that something
# is learnt within the budget; the method-specific settings are the methods' own.
run:
  eval_every: 4
  checkpoint_every: 10
env:
  n_train_tasks: 40
  n_test_tasks: 20
bases:
  pearl:
    net_size: 64
    encoder_hidden: [64, 64, 64]
    meta_batch: 8
    batch_size: 128
    num_train_steps_per_itr: 300
    num_evals: 1
    policy_lr: 1.0e-3
    qf_lr: 1.0e-3
    vf_lr: 1.0e-3
    context_lr: 1.0e-3
    transfer:        # pearl's transfer settings
      batch_size: 32
      dynamics_hidden: [64, 64]
      dynamics_train_steps: 50
      dynamics_batch_size: 128
  mql:               # uncalibrated (docs/results.md, "MQL beside PEARL, IST, HFR and DRaT"):
                     # the cpu preset's widths and learning rate, a shorter adaptation
                     # than the Walker script's 400 steps of 1280
    hidden_sizes: [64, 64]
    batch_size: 128
    lr: 1.0e-3
    num_evals: 1
    main_snap_iters: 100
    sample_mult: 2
  maml:              # at most ~8 minutes a run on 2 cores (uncalibrated; docs/results.md,
                     # "DRaE-transferred samples in a gradient learner's inner step")
    meta_batch: 10
    rollouts_per_task: 10
    num_evals: 5
    transfer:
      batch_size: 32
      dynamics_hidden: [64, 64]
      dynamics_train_steps: 50
envs:
  point-robot-params:
    run:
      iterations: 72
    bases:
      pearl:
        num_initial_steps: 250
        num_steps_prior: 250
        num_extra_rl_steps_posterior: 250
        # Dense rewards of about -1 per step over T = 50: a shorter horizon and a smaller
        # reward scale keep Q near -80 instead of -8000, which the critic fits within the
        # budget (oyster's 100 / 0.99 were still drifting after 7,000 gradient steps).
        reward_scale: 10.0
        discount: 0.9
      mql:           # PEARL's env steps per iteration (about 2,500): 40 episodes of T = 50,
                     # the reference's 200 TD3 steps per 1,000 env steps
        num_initial_steps: 250
        num_tasks_sample: 40
        num_train_steps: 400
  point-robot-goal-params-sparse:
    run:
      iterations: 48
    bases:
      pearl:
        num_initial_steps: 250
        num_tasks_sample: 5
        num_steps_prior: 150
        num_steps_posterior: 600
        embedding_batch_size: 256
        num_steps_per_eval: 500
      mql:           # by point-robot-params' rule (at most PEARL's 3,750 env steps per
                     # iteration: 40 episodes of T = 50, 200 TD3 steps per 1,000 env steps)
                     # and the family's discount for T = 50 (registry/envs/ sets 0.96 for pearl)
        num_initial_steps: 250
        num_tasks_sample: 40
        num_train_steps: 400
        discount: 0.96
  hopper-params:
    # identical dense reward, dynamics that differ (the paper's second claim, docs/results.md):
    # about 10 minutes a run with --jobs 2 on 2 cores (PEARL, seed 0, the run that set this
    # budget: test return 62 at iteration 3, 218 at 23, 264 at 47; standing still scores 143)
    run:
      iterations: 40
    bases:
      pearl:
        num_initial_steps: 1000
        num_tasks_sample: 5
        num_steps_prior: 400
        num_extra_rl_steps_posterior: 600
      mql:           # at most PEARL's 5,000 env steps per iteration: 25 episodes of T = 200
                     # (fewer steps where the hopper falls), 200 TD3 steps per 5 episodes
        num_initial_steps: 1000
        num_tasks_sample: 25
        num_train_steps: 1000
