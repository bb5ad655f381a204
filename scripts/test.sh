#!/usr/bin/env bash
# Install and run the test suite.
source "$(dirname "$0")/_env.sh"
# two workers (this machine's cores): most tests are single-threaded simulator or Python work.
# BEVKIT_TEST_WORKERS=0 runs them in this process (for a debugger or -s).
python -m pytest -n "${BEVKIT_TEST_WORKERS:-2}" "$@"
