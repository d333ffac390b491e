# PEARL (Rakelly et al. 2019) with oyster's defaults (configs/default.py at 44e20fd).
# A family's registry/envs/<name>.yaml refines these under `bases: pearl:`.
# Its defaults are written once, in the plugin's Config dataclass: src/drat_cli/bases/pearl/base.py (PearlConfig).
# Keys set here would refine them for every run of this plugin; none do today.
base:
  name: pearl
