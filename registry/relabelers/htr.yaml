# Hindsight Task Relabelling, single-episode relabelling, for goal families.
# Its defaults are written once, in the plugin's Config dataclass: src/drat_cli/relabel/htr.py (HTRRelabelConfig).
# Keys set here would refine them for every run of this plugin; none do today.
relabel:
  name: htr
