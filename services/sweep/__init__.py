"""``lbcs sweep``: parameter sweeps over scenarios (:mod:`services.sweep.cli`).

One module per concept: ``spec`` (the spec file), ``build`` (one run's scenario), ``runs``
(an offline or live run and its record), ``engines`` (where offline runs execute), ``report``
(per-cell rows, tables, limits), ``plots``, ``cli``.
"""
