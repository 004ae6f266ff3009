"""``python -m posematcher COMMAND ...`` (see :mod:`posematcher.cli`)."""
import sys

from .cli import main

sys.exit(main())
