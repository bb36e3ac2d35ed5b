"""``mfi-drake sweep``: grids of config fields x controllers x seeds on Dask distributed.

:mod:`.engine` runs a list of points (one plain config each) on a Dask cluster, each into its
own folder, and returns their metrics (``reproduce`` uses it too); :mod:`.grid` turns the
command line into validated points; :mod:`.report` writes ``sweep.csv``, ``summary.csv`` and
the plots; :mod:`.cli` is the subcommand.
"""

from mfi_drake.tools.sweep.engine import Point, point_from_config, run_points

__all__ = ["Point", "point_from_config", "run_points"]
