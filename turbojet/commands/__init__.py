"""One module per ``turbojet`` subcommand; each offers ``add_parser(subparsers)`` and ``run(args)``."""
