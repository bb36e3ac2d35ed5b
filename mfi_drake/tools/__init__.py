"""Tools around the controller: certificates (``certify/``), the paper's comparison
(``reproduce/``), benchmarks (``bench/``) and parameter sweeps on Dask (``sweep/``)."""
