"""``python -m fdi.cli``: how ``fdi up`` starts its services (the same interpreter, the same package)."""

import sys

from fdi.cli import main

sys.exit(main())
