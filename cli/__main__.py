"""``python -m cli`` is ``corevla``."""

from cli import main

main()
