from abs_bench.cli import entry

entry("ecu")
