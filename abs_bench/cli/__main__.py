"""``python -m abs_bench.cli``: the same as ``abs-bench`` (``report`` starts its runs so)."""

import sys

from abs_bench.cli import main

sys.exit(main())
