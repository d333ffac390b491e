# Highest-return trajectories of other tasks, for families whose tasks share one reward.
# Its defaults are written once, in the plugin's Config dataclass: src/drat_cli/relabel/returns.py (ReturnRelabelConfig).
# Keys set here would refine them for every run of this plugin; none do today.
relabel:
  name: return
