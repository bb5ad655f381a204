#!/usr/bin/env bash
# Install and run the test suite.
source "$(dirname "$0")/_env.sh"
python -m pytest "$@"
