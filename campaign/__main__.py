"""``python -m campaign CAMPAIGN.toml --out DIR``; see ``campaign.cli``."""
import sys

from campaign.cli import main

if __name__ == "__main__":
    sys.exit(main())
