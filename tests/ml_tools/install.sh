#!/usr/bin/env sh
# Make the ML tools' environment (requirements.txt; ultralytics without its dependencies). Usage:
#   tests/ml_tools/install.sh VENV PYTHON
set -eu
venv=$1
python=${2:-python3}
here=$(dirname "$0")
rm -rf "$venv"
"$python" -m venv "$venv"
"$venv/bin/python" -m pip install -q --upgrade pip
"$venv/bin/python" -m pip install -q -r "$here/requirements.txt"
"$venv/bin/python" -m pip install -q --no-deps "ultralytics==8.4.190" "ultralytics-platform>=0.1.45"
YOLO_OFFLINE=1 "$venv/bin/python" -c "import datumaro, supervision, ultralytics.data"
touch "$venv/.installed"
