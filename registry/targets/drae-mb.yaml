# drae-mb (ours, not the paper's): DRaE with a model-based correction,
# y = r_j + γ[V̄(ŝ'_j) + w_d (V_DR(s') − V̄(s'))], ŝ'_j = p_ψ^j's mean next state.
# Its defaults are written once, in the plugin's Config dataclass: src/drat_cli/targets/drae.py (DRAEMBConfig).
target:
  name: drae-mb
