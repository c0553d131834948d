"""Subcommands of the ``iiwa-comanip`` console script, one module each.

Each module defines ``HELP`` (one line), ``add_arguments(parser)`` and ``run(args) -> int``.
Heavy imports belong inside ``run`` so that ``iiwa-comanip --help`` stays fast.
"""
