"""`python -m activenav_research`: the same as the `activenav-research` console script."""

import sys

from activenav_research.cli import main

sys.exit(main())
