# Direct DR (paper Sec. 3.2): w_d = p_ψ^j(s'|s,a) / p_ψ^i(s'|s,a), unclipped (SPEC §5).
target:
  name: dr
  horizon: 20                 # window length H of the recursion (whole trajectories when H >= T)
  log_ratio: joint            # joint | per_dim (log ratio divided by the state dim)
  max_log_rho_pi: 3.0         # ρπ = exp(min(log π − log μ, 3)) ≤ 20, keeps products finite
  max_log_w_d: 10.0           # numerical guard only, not a clip in the paper's sense: |log w_d| ≤ 10
  max_abs_value: 1.0e+6        # numerical guard: estimates and targets clamped to ±1e6
