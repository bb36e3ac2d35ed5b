"""Commands built on the library: sweeps (``sweep/``) and, after issue 13's move, the others."""
