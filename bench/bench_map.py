"""Map benchmark: occdiff's map against OctoMap (pyoctomap), side by side in one run.

    python bench/bench_map.py --json bench/results/map-cpu.json     # same as: occdiff bench map

See :mod:`occdiff.client.bench_map` for what is measured.
"""

from __future__ import annotations

import argparse
import sys

from occdiff.client import bench_map

if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    bench_map.add_arguments(parser)
    sys.exit(bench_map.run(parser.parse_args()))
