"""The users' jobs, each a Python API and a `dctjax` subcommand: shift optimisation
(`_optimise`, `_optimise_cli`, the CMA-ES comparison `_compare`), calibration to measured traces
(`_calibrate`, `_calibrate_cli`) and Monte-Carlo over uncertain inputs (`_montecarlo`)."""
