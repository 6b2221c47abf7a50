"""`python -m asmq ...` is the `asmq` command."""

import sys

from asmq.services.cli import main

sys.exit(main())
