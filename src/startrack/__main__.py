"""``python -m startrack`` runs the command line."""

from startrack.cli.main import _entry

__all__: list[str] = []

_entry()
