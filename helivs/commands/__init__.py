"""The subcommands of ``helivs``: one module each, ``add_parser(sub)`` registers its parser and
sets ``func`` to the function that runs it and returns the exit status (docs/INTERFACES.md)."""
