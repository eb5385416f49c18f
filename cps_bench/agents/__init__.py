"""The training algorithms, one registered module each (``algo=<name>``).

Each module declares its hyper-parameter schema and its :class:`~cps_bench.agents.loop.Algorithm`
(models, loss, per-batch update, extra checkpoint state; one learner for one seed or a seed
set, its parameters stacked per seed) and registers both in
:data:`cps_bench.config.registry.ALGOS`; :func:`cps_bench.agents.training.train` (a single seed, a
set of one) and :func:`cps_bench.agents.training.train_seeds` run the registered algorithm of
``cfg.algo`` in the one training loop, :mod:`cps_bench.agents.loop`.
:mod:`cps_bench.agents.stacked` and :mod:`cps_bench.agents.common` hold the other parts they share.
"""
