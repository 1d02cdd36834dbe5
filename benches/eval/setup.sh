#!/usr/bin/env bash
# Install what the evaluation bench needs (idempotent; a second run only checks).
#
#     bash benches/eval/setup.sh [VENV]        # default VENV: $EVAL_VENV or /tmp/eval-venv
#
# - Debian packages (as root, apt-get): libcgal-dev + libeigen3-dev + libgmp-dev + libmpfr-dev
#   (CGAL Poisson and its default solver), cmake + zlib/png/jpeg headers (pypoisson2 builds
#   Kazhdan's PoissonRecon from source), libusb-1.0-0 + libgl1 + libgomp1 (open3d's wheel
#   loads them).
# - A Python venv with numpy, scipy, matplotlib, open3d, pymeshlab, pymeshfix and pypoisson2.
#   pypoisson2 has no wheel: pip compiles PoissonRecon (about 15 minutes on 2 busy cores). If
#   it cannot be installed, the script says so and goes on; the `poisson_dirichlet` peer then
#   fails (recorded per cloud, not fatal).
# - VENV/bin/cgal_poisson, compiled from cgal_poisson.cpp when missing or older than its source.
set -euo pipefail

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
VENV="${1:-${EVAL_VENV:-/tmp/eval-venv}}"

APT_PACKAGES=(libcgal-dev libeigen3-dev libgmp-dev libmpfr-dev cmake g++ make zlib1g-dev libpng-dev
              libjpeg-dev libusb-1.0-0 libgl1 libgomp1)
missing=()
for p in "${APT_PACKAGES[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if ((${#missing[@]})); then
    echo "apt-get install ${missing[*]}"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
fi

if [[ ! -x "$VENV/bin/python" ]]; then
    echo "creating venv $VENV"
    python3 -m venv "$VENV"
    "$VENV/bin/pip" install -q --upgrade pip
fi
PY="$VENV/bin/python"
if ! "$PY" -c "import numpy, scipy, matplotlib, open3d, pymeshlab, pymeshfix" 2>/dev/null; then
    echo "pip install numpy scipy matplotlib open3d pymeshlab pymeshfix"
    "$VENV/bin/pip" install -q numpy scipy matplotlib open3d pymeshlab pymeshfix
fi
if ! "$PY" -c "from poisson import poisson_reconstruction, BoundaryType; BoundaryType.DIRICHLET" 2>/dev/null; then
    echo "pip install pypoisson2 (compiles PoissonRecon; log: $VENV/pypoisson2-build.log)"
    if ! "$VENV/bin/pip" install -v pypoisson2 >"$VENV/pypoisson2-build.log" 2>&1; then
        echo "WARNING: pypoisson2 did not install (see $VENV/pypoisson2-build.log);" \
             "the poisson_dirichlet peer will be recorded as failed" >&2
    fi
fi

EXE="$VENV/bin/cgal_poisson"
if [[ ! -x "$EXE" || "$HERE/cgal_poisson.cpp" -nt "$EXE" ]]; then
    echo "g++ cgal_poisson.cpp -> $EXE"
    g++ -O2 -std=c++17 -DCGAL_EIGEN3_ENABLED -I/usr/include/eigen3 -o "$EXE" "$HERE/cgal_poisson.cpp" -lgmp -lmpfr
fi

"$PY" - <<'EOF'
import importlib.metadata as md
for name in ("numpy", "scipy", "matplotlib", "open3d", "pymeshlab", "pymeshfix", "pypoisson2"):
    try:
        print(f"  {name} {md.version(name)}")
    except md.PackageNotFoundError:
        print(f"  {name}: NOT INSTALLED")
EOF
echo "  cgal_poisson: $EXE"
echo "ready: $PY"
