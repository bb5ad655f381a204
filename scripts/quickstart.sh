#!/usr/bin/env bash
# The main job on a fresh machine: install, then run every stage end to end on a tiny dataset
# (the quickstart pipeline), ending with the evaluation report in data/quickstart/results/.
source "$(dirname "$0")/_env.sh"
bevkit run pipelines/quickstart.toml --workers 2 "$@"
ls data/quickstart/results/
