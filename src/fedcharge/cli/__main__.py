"""``python -m fedcharge.cli``: the ``fedcharge`` command."""

from fedcharge.cli.main import main

main()
