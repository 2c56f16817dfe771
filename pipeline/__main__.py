"""``python -m pipeline``."""

from pipeline.base.arguments import exit_with
from pipeline.cli import main

exit_with(main)
