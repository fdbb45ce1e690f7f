"""Time the whole simulation step of the built-in scenes (all physics the scenes enable).

Usage: python benchmarks/bench_step.py [--device cuda:0] [-f REGEX] [--scale 0.05] [--output out.json]
(the same as ``warpmag bench``).
"""

import sys

from warpmag.bench import main

if __name__ == "__main__":
    sys.exit(main())
