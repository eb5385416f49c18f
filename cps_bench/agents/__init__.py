"""The training algorithms, one registered module each (``algo=<name>``).

Each module declares its hyper-parameter schema and its trainer and registers both in
:data:`cps_bench.registry.ALGOS`; :func:`cps_bench.training.train` runs the registered
trainer of ``cfg.algo``. :mod:`cps_bench.agents.common` holds the parts they share.
"""
