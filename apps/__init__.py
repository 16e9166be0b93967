"""The applications on top of every other package: the ``e3flow`` command (:mod:`apps.cli`), the default job
(:mod:`apps.job`) and the machine check (:mod:`apps.doctor`). ``python -m apps`` runs the ``e3flow`` command."""
