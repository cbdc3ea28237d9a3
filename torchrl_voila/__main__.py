"""``python -m torchrl_voila ...``: the ``voila`` command line (same as the ``voila`` script)."""
import sys

from torchrl_voila.cli.main import main

if __name__ == "__main__":
    sys.exit(main())
