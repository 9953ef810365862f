#!/usr/bin/env python3
"""Generate and compile the model's C library: ``python build.py [--out DIR]``.

The same as ``contirobot build``; see ``python build.py --help``.
"""

import sys

from contirobot_casadi.cli import main

if __name__ == "__main__":
    sys.exit(main(["build", *sys.argv[1:]]))
