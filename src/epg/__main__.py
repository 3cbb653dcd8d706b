"""`python -m epg ...`: the `epg` command."""

import sys

from epg.cli.main import main

sys.exit(main())
