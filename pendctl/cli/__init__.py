"""The command line: argparse subcommands, thin; the work is elsewhere."""
