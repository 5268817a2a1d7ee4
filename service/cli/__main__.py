"""``python -m service.cli``: the ``vprloc`` command."""
import sys

from . import main

sys.exit(main())
