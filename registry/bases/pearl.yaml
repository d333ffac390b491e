# PEARL (Rakelly et al. 2019) with oyster's defaults (configs/default.py at 44e20fd).
# A family's registry/envs/<name>.yaml refines these under `bases: pearl:`.
base:
  name: pearl
  latent_dim: 5                     # z size
  net_size: 300                     # width of Q1, Q2, V and the policy (net_depth layers)
  net_depth: 3
  encoder_hidden: [200, 200, 200]   # context encoder MLP
  meta_batch: 16                    # tasks per gradient step
  batch_size: 256                   # RL transitions per task per gradient step
  embedding_batch_size: 64          # context transitions per task
  num_initial_steps: 2000           # per train task, z ~ prior, before training
  num_tasks_sample: 5               # train tasks collected on per iteration
  num_steps_prior: 400              # z ~ prior, to both buffers
  num_steps_posterior: 0            # z ~ posterior, to both buffers
  num_extra_rl_steps_posterior: 400 # z ~ posterior, RL buffer only
  num_train_steps_per_itr: 2000
  num_evals: 2                      # evaluation repeats per task
  num_steps_per_eval: 600           # steps per evaluation rollout (whole trajectories)
  num_exp_traj_eval: 1              # trajectories before the posterior is first inferred
  discount: 0.99
  soft_target_tau: 0.005
  policy_lr: 3.0e-4
  qf_lr: 3.0e-4
  vf_lr: 3.0e-4
  context_lr: 3.0e-4
  reward_scale: 5.0
  kl_lambda: 0.1
  use_next_obs_in_context: false
  policy_mean_reg_weight: 1.0e-3
  policy_std_reg_weight: 1.0e-3
  replay_buffer_size: 1000000       # per task
  critic_reward: family             # family: sparse in sparse families; dense: oyster's choice
  transfer_batch_size: 64           # transferred transitions per task batch (sample transfer)
  dynamics_hidden: [128, 128]       # per-task dynamics ensemble p_ψ (dr and drae targets)
  dynamics_train_steps: 100         # its Adam steps per iteration, on each task's own buffer
  dynamics_batch_size: 128          # transitions per task per step
  dynamics_shared: false            # one network conditioned on the task (paper Sec. 6)
