"""`python -m rcmctl.cli`."""

import sys

from rcmctl.cli import main

sys.exit(main())
