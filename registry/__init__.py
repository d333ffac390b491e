"""The config registry: YAML files shipped as package data.

Folders: envs/, bases/, relabelers/, targets/, presets/, methods/.
"""
