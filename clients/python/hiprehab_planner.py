#!/usr/bin/env python3
"""hiprehab Python planner: a per-axis sine exercise streamed to hiprehabd as PoseSetpoint.

The program is `hiprehab.planner` (installed as `hiprehab-planner-py`); this file runs it from a
checkout without installing the package (`python3 clients/python/hiprehab_planner.py --help`).
"""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from hiprehab.planner import main  # noqa: E402

if __name__ == "__main__":
    main()
