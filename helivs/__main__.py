import sys

from helivs.cli import main

sys.exit(main())
