"""`python -m cerevla_models.cli`."""

import sys

from cerevla_models.cli import main

sys.exit(main())
