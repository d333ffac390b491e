# Plain relabelled TD target r_j + γ(1 − d)·V̄(s'), as HTR, HFR and AIR use.
# Its defaults are written once, in the plugin's Config dataclass: src/drat_cli/targets/td.py (TDConfig).
# Keys set here would refine them for every run of this plugin; none do today.
target:
  name: td
