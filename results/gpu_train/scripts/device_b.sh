#!/usr/bin/env bash
# Call B (carry .devpack/q2 and .snap): install the pack, launch the 1M run detached, wait for it (WAIT_B s).
# WARMUP_EXTRA: flags for the warm-up run only (e.g. --profile-steps); WAIT_B_UNTIL: wait until that many s into the call.
# If the run dies early with FLAGS_TRY, it is launched again with FLAGS_SAFE.
set -u
cp -r .devpack/q2/. /root/dp/ && bash /root/dp/install_on_device.sh > /root/install.log 2>&1; echo "install rc $?"; tail -1 /root/install.log
rm -rf /root/snap && cp -r .snap /root/snap && cd /root/snap
export PYTHONPATH=/root/dp/pkgs:/root/dp/site:$PWD
BASE="--env FrankaPushButton-v0 --config C5 --num-envs 50 --seed 0 --total-steps 1000000 --device cuda --backend warp --compile --tf32 --checkpoint-buffer-gb 0 --no-progress-bar --max-wall-s 840 --overlap-updates --overlap-eval"
launch() { rm -rf /root/runs/c5; echo "$1" > /root/flags.txt
  setsid nohup python train/rapid.py $BASE $1 --run-dir /root/runs/c5 > /root/run.log 2>&1 < /dev/null & echo $! > /root/run.pid; }
if [ -n "${WARMUP_STEPS:-}" ]; then   # fill inductor's on-disk caches (autotuning) with the same graphs first
  timeout ${WARMUP_S:-300} python train/rapid.py $BASE ${FLAGS_TRY:-} --total-steps $WARMUP_STEPS --eval-every 100000 \
    ${WARMUP_EXTRA:-} --run-dir /root/runs/warm > /root/warm.log 2>&1; echo "warm-up rc $? after $SECONDS s"
  mkdir -p $OUT/warm; cp /root/warm.log $OUT/warm/; for f in summary.json events.jsonl profile.txt profile.json.gz; do
    cp /root/runs/warm/$f $OUT/warm/ 2>/dev/null; done; fi
[ -n "${WAIT_B_UNTIL:-}" ] && WAIT_B=$(( WAIT_B_UNTIL - SECONDS ))   # wait until this many s into the call
launch "${FLAGS_TRY:-}"
T0=$(date +%s); relaunched=0
while [ $(( $(date +%s) - T0 )) -lt ${WAIT_B:-540} ]; do
  sleep 5; [ -f /root/runs/c5/summary.json ] && break
  if ! kill -0 $(cat /root/run.pid) 2>/dev/null && [ $relaunched = 0 ]; then
    echo "run died after $(( $(date +%s) - T0 )) s:"; tail -30 /root/run.log; cp /root/run.log $OUT/run_died.log
    relaunched=1; launch "${FLAGS_SAFE:-}"; fi
done
echo "flags: $(cat /root/flags.txt)"; tail -3 /root/run.log; cp /root/run.log $OUT/run_b.log
[ -f /root/runs/c5/summary.json ] && { mkdir -p $OUT/run; for f in config.json metrics.jsonl events.jsonl summary.json; do cp /root/runs/c5/$f $OUT/run/; done; grep -o '"wall_s": [0-9.]*' /root/runs/c5/summary.json; }
true
