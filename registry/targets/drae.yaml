# DRaE (DRaT, Algorithm 1 line 10): w_d = clip(p_ψ^j(s'|s,a) / N(s'; s', σ), ρ_l, rho_max),
# ρ_l = mean of clip(ρ_var, 0, 1) over the previous iteration's transitions, starting at 0.
# Its defaults are written once, in the plugin's Config dataclass: src/drat_cli/targets/drae.py (DRAEConfig).
# Keys set here would refine them for every run of this plugin; none do today.
target:
  name: drae
