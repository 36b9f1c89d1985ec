"""Table II / Fig. 4 reproduction: TRBST vs SoftNeRF w/o error-guide vs SoftNeRF on one dataset.

The same as `softnerf bench reproduce` (same options, see --help): trains the rows with one budget and
`--seeds N` seeds (default 1), evaluates them on the test split, prints Table II (ours as mean ± std over
the seeds, and the paper's rows) and the comparisons the spread supports, and writes OUT/report.md,
OUT/results.json (the JSON of this benchmark), curves and figures. For citable numbers, run it from a
committed tree (`--require-clean` refuses anything else; the report names the commit either way).

    .venv/bin/python benchmarks/reproduce_table2.py --data data/default --out runs/table2 --budget fast \
        --seeds 3 --require-clean
"""

from __future__ import annotations

import sys

from softnerf.experiments.commands import bench

if __name__ == "__main__":
    bench(["reproduce", *sys.argv[1:]], prog="benchmarks/reproduce_table2.py")
