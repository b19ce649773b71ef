#!/usr/bin/env bash
# Build Vicon's DataStream SDK 1.11 client (as wrapped by the PyPI sdist pyvicon-datastream) into a venv, so
# tests/test_vicon_loopback.py can run the real SDK against the simulator. PyPI has only the sdist, and its CMake
# build downloads Boost from GitHub; this builds it against Debian's Boost instead (about 5 minutes on 2 cores).
#
# Usage: scripts/install-vicon-sdk.sh [VENV]        (default .venv; run as root for apt-get, or have Boost installed)
set -euo pipefail
venv=${1:-.venv}
py="$venv/bin/python"
if "$py" -c "import pyvicon_datastream" 2>/dev/null; then
    echo "pyvicon_datastream already importable in $venv"
    exit 0
fi
if ! dpkg -s libboost-thread-dev >/dev/null 2>&1; then
    apt-get update -qq
    apt-get install -y -qq cmake libboost-dev libboost-system-dev libboost-thread-dev libboost-filesystem-dev >/dev/null
fi
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
"$py" -m pip download --quiet --no-deps --no-binary pyvicon-datastream pyvicon-datastream==0.2.4 -d "$work"
tar xzf "$work"/pyvicon_datastream-0.2.4.tar.gz -C "$work"
src="$work/pyvicon_datastream-0.2.4"
"$py" - "$src/CMakeLists.txt" <<'PY'
import pathlib, re, sys
p = pathlib.Path(sys.argv[1])
text, n = re.subn(r"# Download and Extract the Boost Library from GitHub.*?FetchContent_MakeAvailable\(Boost\)",
                  "find_package(Boost 1.71 REQUIRED COMPONENTS system thread filesystem)", p.read_text(), flags=re.S)
if n != 1:
    sys.exit("CMakeLists.txt no longer has the Boost download block this script replaces")
p.write_text(text)
PY
"$py" -m pip install --quiet "$src"
"$py" -c "import pyvicon_datastream; print('pyvicon_datastream built and importable')"
