"""``python -m stplug COMMAND ...``: the same as the ``stplug`` command."""

from stplug.recipes.cli import main

main()
