"""Imported only by the Dask fork server (:data:`controllers.campaign.PRELOAD`).

One short validation on the Python plant loads every compiled kernel (numba caches of the
plant, the Kalman filter, the controllers) and python-control once, in the server; workers
forked from it then start warm instead of each paying that on its first run.
"""
from dsd_fmu.params import nominal

from .campaign import Campaign
from .cli_validate import run_validation

run_validation(nominal(), regimes=(2,), backend="python", monte_carlo=0, robustness=False,
               seed=0, campaign=Campaign(serial=True))
