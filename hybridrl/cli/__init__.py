"""The command lines: ``hybridrl-train``, ``hybridrl-evaluate``, ``hybridrl-export`` and
``hybridrl-quantize`` (console entry points, ``pyproject.toml``), the same programs as
``scripts/train.py``, ``scripts/evaluate.py``, ``scripts/export.py`` and ``scripts/quantize.py``
(which run these modules).  Each ``entry()`` turns bad input into one line and exit status 2."""
