"""An example drat plugin package: a family, a relabeler, a value target and a base (see
README.md and docs/plugins.md: together they are the plugin tutorial)."""
