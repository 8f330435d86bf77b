#!/bin/bash
# Run "$@" with the background benchmark processes paused (SIGSTOP) and resume them after: one study or
# reproduction on the other vCPU moved speed ratios by +-10%. The later speed figures in docs/results.md were
# measured this way, e.g.  bash benchmarks/quiet.sh python -m benchmarks.settle_ab --baseline /tmp/base
pids=$(pgrep -f "tune_paper_metric|benchmarks.reproduce|multiprocessing.spawn" | grep -v "^$$\$" | tr '\n' ' ')
[ -n "$pids" ] && kill -STOP $pids
"$@"; rc=$?
[ -n "$pids" ] && kill -CONT $pids
exit $rc
