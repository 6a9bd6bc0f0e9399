"""`python -m cerevla_data.cli ...`: the `cerevla-data` command without the console script."""

import sys

from cerevla_data.cli import main

sys.exit(main())
