# IST: per-decision importance sampling V_IS(s_t) = ρπ(t)[r_j(t) + γ w_d(t) V_IS(s_{t+1})],
# no control variate; with DRaT's dynamics weights by default (paper Sec. 5.2, SPEC §5).
target:
  name: is
  horizon: 20                 # window length H of the recursion (whole trajectories when H >= T)
  dynamics_weight: drae       # drae (clipped p^j/N(σ), as DRaT) | direct (p^j/p^i, as dr) | none (1)
  sigma: null                 # drae weights: reference std σ; null = smallest std p_ψ^j predicts
  rho_max: 1.0                # drae weights: upper clip of w_d
  log_ratio: joint            # joint | per_dim (geometric mean over state dims)
  max_log_rho_pi: 3.0         # ρπ = exp(min(log π − log μ, 3)) ≤ 20, keeps products finite
  max_log_w_d: 10.0           # direct weights: numerical guard |log w_d| ≤ 10
  max_abs_value: 1.0e+6        # numerical guard: estimates and targets clamped to ±1e6
