"""The training algorithms, one registered module each (``algo=<name>``).

Each module declares its hyper-parameter schema and its :class:`~cps_bench.agents.loop.Algorithm`
(models, loss, per-batch update, extra checkpoint state) and registers both in
:data:`cps_bench.config.registry.ALGOS`; :func:`cps_bench.agents.training.train` runs the registered
algorithm of ``cfg.algo`` in the one training loop, :mod:`cps_bench.agents.loop`.
:mod:`cps_bench.agents.common` holds the other parts they share.
"""
