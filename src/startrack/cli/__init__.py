"""The ``startrack`` command line: one module per stage, wired by :mod:`startrack.cli.main`."""

__all__: list[str] = []
