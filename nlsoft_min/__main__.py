"""``python -m nlsoft_min`` runs the command line (see ``nlsoft_min.cli``)."""

import sys

from nlsoft_min.cli import main

sys.exit(main())
