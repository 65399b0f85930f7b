"""Sweeps and Monte Carlo on Dask (``emass sweep``): spec, backends, the Parquet store, the runner, reports.

Modules: :mod:`.spec` (the TOML spec and its points), :mod:`.physics` (the C kernel's batch), :mod:`.device`
(sim:// and emu:// through the bench session), :mod:`.results` (rows and the Parquet dataset),
:mod:`.runner` (Dask), :mod:`.report` (the HTML report), :mod:`.cli`.
"""
