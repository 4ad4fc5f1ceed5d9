"""`python -m gesture_core ...` is the `gesture` command."""

import sys

from .cli import main

sys.exit(main())
