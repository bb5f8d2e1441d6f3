#!/usr/bin/env bash
# The pymavlink cross-checks (issue 7). Needs `pip install pymavlink` and DREAMFLY_BIN.
set -euo pipefail
cd "$(dirname "$0")"
python3 gcs_vs_sim_vehicle.py
python3 vehicle_checks_edge.py ardupilot
python3 vehicle_checks_edge.py px4
