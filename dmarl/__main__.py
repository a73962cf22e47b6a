"""``python -m dmarl`` = the ``dmarl`` command."""

from dmarl.cli import main

main()
