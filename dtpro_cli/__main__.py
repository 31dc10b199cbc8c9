"""``python -m dtpro_cli`` is the ``dtpro`` console script."""

import sys

from dtpro_cli.main import main

sys.exit(main())
