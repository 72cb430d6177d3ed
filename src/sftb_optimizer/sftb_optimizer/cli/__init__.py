"""The command-line tools (each module's ``main`` is an entry point)."""
