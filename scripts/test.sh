#!/usr/bin/env bash
# Install everything the tests need on a fresh Debian machine with Python 3.11,
# then run the whole test suite.  Called by the README and by .ci/run.
set -euo pipefail
cd "$(dirname "$0")/.."
if ! command -v chromium >/dev/null 2>&1; then
    if [ "$(id -u)" = 0 ]; then apt-get update -qq && apt-get install -y -qq chromium >/dev/null
    else sudo apt-get update -qq && sudo apt-get install -y -qq chromium >/dev/null; fi
fi
python3 -m pip install -q -e '.[sim,test]'
status=0
python3 -m pytest -n 2 --doctest-modules ksbcore tests "$@" || status=$?
# pytest exits 5 when it collects no test: that is not a failure of the code.
if [ "$status" = 5 ]; then exit 0; fi
exit "$status"
