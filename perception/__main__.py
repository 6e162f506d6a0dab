"""Entry point of `python -m perception`."""

import sys

from perception.cli import main

sys.exit(main())
