"""``python -m cps_bench.report <sweep dir>``: the report of a sweep."""

import sys

from cps_bench.report.build import main

sys.exit(main())
