"""``python -m deadbeat``: the same as the ``deadbeat`` command."""

from .cli import main

main()
