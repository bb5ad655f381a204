#!/usr/bin/env bash
# Install and run the test suite.
source "$(dirname "$0")/_env.sh"
# two workers (this machine's cores): most tests are single-threaded simulator or Python work.
# BEVKIT_TEST_WORKERS=0 runs them in this process (for a debugger or -s).
# --dist loadscope keeps a module's tests on one worker, so its module fixtures (a trained
# model, a rasterised copy of the dataset) are built once, not once per worker.
python -m pytest -n "${BEVKIT_TEST_WORKERS:-2}" --dist loadscope "$@"
