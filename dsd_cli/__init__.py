"""The ``dsd`` command line: the top layer, a thin shell over the library.

Layers (imports run one way, checked by ``lint-imports``)::

    dsd_cli  ->  controllers  ->  sysid  ->  dsd_fmu

One module per command group (``plant``, ``fmu``, ``plan``, ``identify``, ``validate``,
``pipeline``, ``sweep``); :mod:`dsd_cli.main` dispatches to them.
"""
