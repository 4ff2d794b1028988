#!/usr/bin/env python
"""Reproduce the paper's Table I and Figs. 3-4: the same as ``gflock reproduce``.

    python scripts/reproduce_table1.py --quick            # shipped BRIAN rules, 3 held-out seeds
    python scripts/reproduce_table1.py                    # shipped rules, 30 held-out seeds
    python scripts/reproduce_table1.py --optimize         # tune BRIAN first (CMA-ES at 20, 60, 100 robots
                                                          # and the generalist): how the shipped rules are made

Every option of ``gflock reproduce --help`` applies.
"""

import os
import sys

os.environ.setdefault("MPLBACKEND", "Agg")  # files only

from optimizers.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["reproduce", *sys.argv[1:]]))
