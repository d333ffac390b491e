# dr2 (ours, beyond the paper): doubly robust in the policy AND the dynamics, a model-based
# control variate in every step of the recursion,
# V_DR2(s_t) = V(s_t) + c_t [r̂_j + γ(V̄(ŝ'_j) + w_d (V_DR2(s_{t+1}) − V̄(s_{t+1}))) − Q(s_t, a_t)],
# r̂_j task j's reward at p_ψ^j's mean next state ŝ'_j, c_t = ρπ (trace: is) or min(1, ρπ)
# (trace: retrace); exact with an exact critic and model for every w_d (docs/design.md).
# Its defaults are written once, in the plugin's Config dataclass: src/drat_cli/targets/dr2.py (DR2Config).
# Keys set here would refine them for every run of this plugin; none do today.
target:
  name: dr2
