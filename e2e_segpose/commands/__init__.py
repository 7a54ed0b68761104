"""``segpose`` subcommands, one module each (see :mod:`e2e_segpose.cli`)."""
