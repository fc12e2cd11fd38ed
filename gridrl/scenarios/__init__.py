"""Layer 3: the control problem and its snapshots, labels and datasets.

``problem`` (``ControlProblem``: limits, monitored flows, the benchmark), ``sampler`` (disturbance
snapshots), ``oracle`` (the LP + AC re-dispatch oracle; its network model in ``oracle_network``, its
LP in ``oracle_lp``, one snapshot's rounds in ``oracle_rounds``), ``optimum`` (the AC-OPF reference),
``dataset`` (``make_dataset``, with ``dataset_config``, ``dataset_arrays``, ``dataset_chunks``,
``dataset_work``, ``dataset_store``), ``workers`` (worker processes that build their state once) and
``executors`` (the same workers on Ray actors).
"""
