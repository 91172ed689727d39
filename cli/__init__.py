"""The `dual-aeb` command line: one entry point, each component owns its sub-commands."""
