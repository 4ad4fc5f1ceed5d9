"""`python -m gesture_core ...` is the `gesture` command."""

from .cli import run

run()
