"""``python -m posematcher`` = the ``posematcher`` command line."""
import sys

from posematcher.cli import main

sys.exit(main())
