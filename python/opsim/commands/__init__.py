"""Subcommands of the ``opsim`` CLI, one module each."""
