"""Subcommands of ``gflock`` (one module each, see ``optimizers.cli``)."""
