# Hindsight Foresight Relabeling, hfr-q: k ~ softmax_k(U(τ, k) − log Z_k).
# Its defaults are written once, in the plugin's Config dataclass: src/drat_cli/relabel/hfr.py (HFRRelabelConfig).
# Keys set here would refine them for every run of this plugin; none do today.
relabel:
  name: hfr
