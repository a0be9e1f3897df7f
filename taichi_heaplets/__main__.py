"""``python -m taichi_heaplets`` is the ``heaplets`` command."""
import sys

from .cli import main

sys.exit(main())
