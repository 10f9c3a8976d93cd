"""``python -m ckil`` is the ``ckil`` command."""

import sys

from ckil.cli import main

sys.exit(main())
