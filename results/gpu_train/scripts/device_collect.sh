#!/usr/bin/env bash
# A later call of a study session (carry .snap): wait until every sweep on the machine has finished
# or WAIT s have passed, then bring back the small files of its runs (finished and, with
# INCOMPLETE=1, unfinished ones) under $OUT/study/<sweep root>/ and each run's log tail.
set -u
cd /root/snap && export PYTHONPATH=/root/dp/pkgs:/root/dp/site:$PWD
T0=$(date +%s)
while [ $(( $(date +%s) - T0 )) -lt ${WAIT:-540} ] && pgrep -f "train/sweep.py" > /dev/null; do sleep 10; done
pgrep -f "train/sweep.py" > /dev/null && echo "sweep still running after ${WAIT:-540} s" || echo "no sweep running"
mkdir -p $OUT/study $OUT/logs
for root in /root/runs/sweep*; do   # one folder per sweep root: two roots hold runs of the same names
  [ -d "$root" ] && python analysis/collect_runs.py $root --to $OUT/study/$(basename $root) ${INCOMPLETE:+--include-incomplete}; done
cp /root/sweeps.txt /root/sweep_*.log $OUT/ 2>/dev/null
for f in /root/runs/sweep*/logs/*.log; do [ -f "$f" ] && tail -20 "$f" > $OUT/logs/$(basename $(dirname $(dirname $f)))_$(basename $f); done
grep -ho '"wall_s": [0-9.]*\|"complete": [a-z]*\|"freeze_step": [0-9a-z]*\|"final_success": [0-9.]*' $OUT/study/*/*/summary.json 2>/dev/null | paste - - - - | head -40
true
