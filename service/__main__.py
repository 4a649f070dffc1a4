"""``python -m service [flags]`` is ``monopair serve [flags]``."""

import sys

from monopair.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["serve", *sys.argv[1:]]))
