"""The `sloshplan` command line (placeholder until the pipeline lands)."""

import sys


def main() -> None:
    print("sloshplan: under construction", file=sys.stderr)
    sys.exit(1)
