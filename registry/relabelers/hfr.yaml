# Hindsight Foresight Relabeling, hfr-q: k ~ softmax_k(U(τ, k) − log Z_k) (SPEC §4).
relabel:
  name: hfr
  cache_size: 500             # recent trajectories whose relabelling decisions make up D_j
  utility_batch_size: 64      # start states per utility U(τ, k) (HFR's utility_batch_size)
  log_z_samples: 20           # contexts of task k's own data averaged in log Z_k
  original_prob: 0.5          # chance a new trajectory stays with its own task (no transfer)
  utility_chunk_size: 512     # most rows per critic.utility call (bounds memory, not results)
