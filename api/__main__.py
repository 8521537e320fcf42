"""`python -m api serve|submit|status|result|demo` (the same commands as `tuner ...`)."""

import sys

from api.cli import main

if __name__ == "__main__":
    sys.exit(main())
