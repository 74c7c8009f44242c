"""``python -m ilqarm_exec`` runs the ``ilqarm`` command line."""

import sys

from .cli import main

sys.exit(main())
