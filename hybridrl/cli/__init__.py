"""The command lines: ``hybridrl-train``, ``hybridrl-evaluate``, ``hybridrl-export`` and
``hybridrl-quantize`` (console entry points, ``pyproject.toml``), the same programs as
``scripts/train.py``, ``scripts/evaluate.py``, ``scripts/export.py`` and ``scripts/quantize.py``
(which run these modules).  Each ``entry()`` turns bad input into one line and exit status 2."""


def run_main(main) -> None:
    """An entry point: ``main()``, a :class:`hybridrl.config.BadInput` printed as its one line
    to stderr and exited with its status (no traceback for a user's mistake)."""
    import sys

    from hybridrl.config import BadInput

    try:
        main()
    except BadInput as err:
        print(err, file=sys.stderr)
        raise SystemExit(err.code) from None
