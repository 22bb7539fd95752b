"""`python -m cli ARGS`: the `intap` command."""

import sys

from cli.main import main

sys.exit(main())
