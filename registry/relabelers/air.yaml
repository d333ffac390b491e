# Approximate inverse-RL relabelling, Generalized Hindsight's percentile rule.
# Its defaults are written once, in the plugin's Config dataclass: src/drat_cli/relabel/air.py (AIRRelabelConfig).
# Keys set here would refine them for every run of this plugin; none do today.
relabel:
  name: air
