"""An example drat plugin package (see README.md: it is the plugin tutorial)."""
