"""``python -m abs_bench.report``: the same as ``abs-bench report``."""

import sys

from abs_bench.cli import main

sys.exit(main(["report", *sys.argv[1:]]))
