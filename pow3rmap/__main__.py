"""``python -m pow3rmap`` is the ``pow3rmap`` command."""

from .cli import entry

entry()
