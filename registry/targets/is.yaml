# IST: per-decision importance sampling V_IS(s_t) = ρπ(t)[r_j(t) + γ w_d(t) V_IS(s_{t+1})],
# no control variate; with DRaT's dynamics weights by default (paper Sec. 5.2).
# Its defaults are written once, in the plugin's Config dataclass: src/drat_cli/targets/importance.py (ISConfig).
# Keys set here would refine them for every run of this plugin; none do today.
target:
  name: is
