# DRaE (DRaT, Algorithm 1 line 10): w_d = clip(p_ψ^j(s'|s,a) / N(s'; s', σ), ρ_l, rho_max),
# ρ_l = mean of clip(ρ_var, 0, 1) over the previous iteration's transitions, starting at 0.
target:
  name: drae
  horizon: 20                 # window length H of the recursion (whole trajectories when H >= T)
  sigma: null                 # reference std σ (normalised space); null = smallest std p_ψ^j predicts
  rho_max: 1.0                # upper clip of w_d (the ratio is ≤ 1 when σ ≤ every predicted std)
  log_ratio: joint            # joint (the paper) | per_dim (geometric mean over state dims, ours)
  max_log_rho_pi: 3.0         # ρπ = exp(min(log π − log μ, 3)) ≤ 20, keeps products finite
  max_abs_value: 1.0e+6        # numerical guard: estimates and targets clamped to ±1e6
