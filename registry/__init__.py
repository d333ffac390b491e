"""The config registry: YAML files shipped as package data (envs/, bases/, relabelers/, targets/, presets/, methods/)."""
