"""Subcommands of the ``microneuro`` CLI."""
