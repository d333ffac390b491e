# No sample transfer: plain PEARL.
# Its defaults are written once, in the plugin's Config dataclass: src/drat_cli/relabel/none.py (NoRelabelConfig).
# Keys set here would refine them for every run of this plugin; none do today.
relabel:
  name: none
