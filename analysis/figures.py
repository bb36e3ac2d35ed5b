"""Redraw the paper's figures from a folder of runs: ``python analysis/figures.py RUNS OUT``.

A thin wrapper: the figures live in :mod:`mfi_drake.tools.reproduce.figures` (``mfi-drake
reproduce`` draws them too).
"""

import sys

from mfi_drake.tools.reproduce.figures import main

if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
