#!/usr/bin/env bash
# The official OpenLane-V2 kit (openlanev2 2.1.0 from PyPI) in its pinned
# environment, for benchmarks/bench_vs_kit.py only: Python 3.8, numpy 1.23.5,
# scipy 1.8.0, similaritymeasures 1.5.0. Its F-score dependencies are left out.
set -euo pipefail
cd "$(dirname "$0")/.."
py=$(ls -d /root/.pyenv/versions/3.8.*/bin/python3 2>/dev/null | tail -n 1 || true)
py=${KIT_PYTHON:-${py:-python3.8}}
"$py" -m venv .kit
.kit/bin/pip install -q --upgrade pip
.kit/bin/pip install -q "numpy==1.23.5" "scipy==1.8.0" "similaritymeasures==1.5.0" tqdm "shapely==2.0.0" iso3166 chardet
.kit/bin/pip install -q --no-deps "openlanev2==2.1.0"
# For benchmarks/bench_fscore.py: the kit pins OR-Tools 9.2.9972, no longer served; 9.3 gives the same numbers.
.kit/bin/pip install -q "ortools==9.3.10497"
echo "kit ready: .kit/bin/python"
