#!/usr/bin/env bash
# The main job on a fresh machine: install, collect a small expert dataset, summarise it.
source "$(dirname "$0")/_env.sh"
bevkit collect data/quickstart --town grid --routes 8 --workers 2 "$@"
bevkit info data/quickstart
