#!/bin/sh
# `sh training/burst_run.sh MINUTES ...`: the offline machine's training run (training/offline/run.sh).
exec sh "$(dirname "$0")/offline/run.sh" "$@"
