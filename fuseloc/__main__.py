"""`python -m fuseloc ...`: the `fuseloc` command line (jobs/cli.py)."""
import sys

from .jobs.cli import main

if __name__ == "__main__":
    sys.exit(main())
