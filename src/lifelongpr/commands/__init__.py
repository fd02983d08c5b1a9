"""Subcommands of the ``lifelongpr`` console script, one module each (see ``lifelongpr.cli``)."""
