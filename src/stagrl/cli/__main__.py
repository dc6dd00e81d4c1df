"""``python -m stagrl.cli``: the ``stagrl`` command."""

import sys

from stagrl.cli import main

sys.exit(main())
