#!/usr/bin/env bash
# Build a pyvicon-datastream wheel without the internet (docs/libraries.md, pyvicon-datastream).
#
#   bash scripts/build-pyvicon.sh [WHEEL_DIR]      (default: .wheels/ in the repository)
#
# pyvicon-datastream ships as an sdist only, and its CMakeLists fetches Boost 1.81 from GitHub
# with FetchContent, which fails offline. Debian's Boost 1.81 libraries do the same job: we hand
# FetchContent a tiny source directory of our own (FETCHCONTENT_SOURCE_DIR_BOOST) that defines
# the targets the SDK links against (Boost::system, Boost::thread, Boost::filesystem) from the
# system libraries, and forbid any download (FETCHCONTENT_FULLY_DISCONNECTED). asio and the other
# header-only parts come from /usr/include (libboost1.81-dev, pulled in by the -dev packages).
#
# Needs: libboost-system1.81-dev libboost-thread1.81-dev libboost-filesystem1.81-dev and a C++
# compiler (scripts/setup-system.sh installs them). The build's Python requirements (scikit-build,
# cmake, ninja, numpy) come from PyPI through pip's build isolation as usual.
# The wheel links Debian's libboost_*.so.1.81.0 at run time. A wheel already in WHEEL_DIR is kept
# (about a minute on 2 cores otherwise). Install with: pip install --find-links WHEEL_DIR ...
set -euo pipefail
VERSION=0.2.4
root="$(cd "$(dirname "$0")/.." && pwd)"
out="${1:-$root/.wheels}"
python="${PYTHON:-python3}"
mkdir -p "$out"
out="$(cd "$out" && pwd)"
tag="$("$python" -c 'import sys; print(f"cp{sys.version_info[0]}{sys.version_info[1]}")')"
if ls "$out"/pyvicon_datastream-"$VERSION"-"$tag"-*.whl >/dev/null 2>&1; then
  echo "build-pyvicon: $(ls "$out"/pyvicon_datastream-"$VERSION"-"$tag"-*.whl) already built"
  exit 0
fi
for lib in system thread filesystem; do
  if [ ! -e /usr/lib/x86_64-linux-gnu/libboost_$lib.so ] && ! ldconfig -p | grep -q "libboost_$lib.so "; then
    echo "build-pyvicon: libboost_$lib.so not found: apt-get install libboost-$lib""1.81-dev" >&2
    exit 1
  fi
done
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
if ! "$python" -m pip --version >/dev/null 2>&1; then
  # A Python without pip (Debian's own): build from a throwaway venv of the same interpreter.
  "$python" -m venv "$work/venv"
  python="$work/venv/bin/python"
fi
shim="$work/boost-shim"
mkdir -p "$shim"
# Added with add_subdirectory() by FetchContent_MakeAvailable(Boost) in the SDK's CMakeLists,
# so it runs inside the SDK's project (languages enabled, Threads found).
cat >"$shim/CMakeLists.txt" <<'EOF'
cmake_minimum_required(VERSION 3.18)
foreach(lib system thread filesystem)
  find_library(CELLRT_BOOST_${lib} NAMES boost_${lib} REQUIRED)
  add_library(cellrt_boost_${lib} INTERFACE)
  target_link_libraries(cellrt_boost_${lib} INTERFACE ${CELLRT_BOOST_${lib}})
  add_library(Boost::${lib} ALIAS cellrt_boost_${lib})
endforeach()
EOF
export SKBUILD_CONFIGURE_OPTIONS="-DFETCHCONTENT_SOURCE_DIR_BOOST=$shim -DFETCHCONTENT_FULLY_DISCONNECTED=ON"
echo "build-pyvicon: building pyvicon-datastream $VERSION (offline Boost) into $out"
"$python" -m pip wheel --no-deps --no-binary pyvicon-datastream -w "$work/wheel" "pyvicon-datastream==$VERSION" \
  >"$work/build.log" 2>&1 || { tail -40 "$work/build.log" >&2; echo "build-pyvicon: build failed" >&2; exit 1; }
cp "$work"/wheel/pyvicon_datastream-*.whl "$out"/
echo "build-pyvicon: $(ls "$out"/pyvicon_datastream-"$VERSION"-*.whl)"
