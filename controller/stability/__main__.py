"""``python -m controller.stability``: the command line of :func:`controller.stability.main`."""
import sys

from .cli import main

sys.exit(main())
