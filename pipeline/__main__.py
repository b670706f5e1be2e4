"""``python -m cmgpipe``: the command line."""

from cmgpipe.app.cli import main

main()
