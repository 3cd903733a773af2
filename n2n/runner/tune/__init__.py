"""``n2n tune``: hyper-parameter search with Optuna, each trial an ordinary n2n run in the stage store.

``study`` is the study (spec, storage, samplers, pruners, budget, recovery), ``space`` its search
space, ``worker`` one trial and the worker loop (started through the sweep's launcher contract),
``report`` what a study leaves in DIR, ``args`` the command line, and ``variants`` the ``tune:``
section of a sweep. Nothing is imported here: ``n2n --help`` stays instant.
"""
