# Direct DR (paper Sec. 3.2): w_d = p_ψ^j(s'|s,a) / p_ψ^i(s'|s,a), unclipped.
# Its defaults are written once, in the plugin's Config dataclass: src/drat_cli/targets/drae.py (DRConfig).
# Keys set here would refine them for every run of this plugin; none do today.
target:
  name: dr
