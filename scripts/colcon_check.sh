#!/usr/bin/env bash
# Build and test the three packages with colcon, as a ROS 2 workspace would, without touching the repo:
#
#   scripts/colcon_check.sh [WORKDIR] [-- PYTEST ARGS...]      e.g.  scripts/colcon_check.sh /tmp/cws -- -k bad_inputs
#
# colcon (colcon-core, colcon-ros, ...) goes into a scratch venv under WORKDIR (pip, from PyPI); it runs on
# the project's .venv python (rclpy, numpy, ...) with colcon's own packages on PYTHONPATH, except its
# setuptools/pytest (the .venv pins setuptools<80, which colcon-core needs). build/, install/ and log/
# go to WORKDIR. Exit status: colcon test's with --return-code-on-test-failure (non-zero on a failing test).
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
work="${1:-/tmp/furuta-colcon}"
[ "${1:-}" = "--" ] && work=/tmp/furuta-colcon
shift || true
[ "${1:-}" = "--" ] && shift
mkdir -p "$work"
if [ ! -x "$work/venv/bin/python" ]; then
  python3 -m venv "$work/venv"
  "$work/venv/bin/pip" install -q "setuptools<80" colcon-core colcon-ros colcon-python-setup-py colcon-test-result \
    colcon-package-information colcon-package-selection colcon-defaults colcon-metadata colcon-output
fi
lib="$work/colcon-lib"
if [ ! -d "$lib" ]; then
  mkdir -p "$lib"
  site=$(echo "$work"/venv/lib/python3*/site-packages)
  for f in "$site"/*; do
    case "$(basename "$f")" in
      setuptools*|pkg_resources|_distutils_hack|distutils-precedence.pth|pip|pip-*|pytest*|_pytest|pluggy*|\
      iniconfig*|packaging*|pygments*|coverage*|__pycache__) ;;
      *) ln -s "$f" "$lib/" ;;
    esac
  done
fi
colcon() { PYTHONPATH="$lib" "$here/run" python -c 'import sys; from colcon_core.command import main; sys.exit(main())' "$@"; }
cd "$work"
colcon --log-base "$work/log" build --base-paths "$here/src" --build-base "$work/build" --install-base "$work/install" \
  --metas "$here/colcon.meta"
set +e
colcon --log-base "$work/log" test --base-paths "$here/src" --build-base "$work/build" --install-base "$work/install" \
  --return-code-on-test-failure ${1:+--pytest-args "$@"}
rc=$?
set -e
colcon --log-base "$work/log" test-result --test-result-base "$work/build" || true
exit $rc
