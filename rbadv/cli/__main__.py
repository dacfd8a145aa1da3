"""``python -m rbadv.cli``: the command line (``rbadv.cli.main``)."""
import sys

from rbadv.cli import main

sys.exit(main())
