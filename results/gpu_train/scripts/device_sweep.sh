#!/usr/bin/env bash
# Call B of a study session (carry .devpack/q2 and .snap; call A as for the 1M run): install the
# pack, then launch train/sweep.py detached, JOBS runs at a time on the one GPU, and wait until
# WAIT_UNTIL s into the call. Later calls (carry .snap): device_collect.sh.
#   SWEEP_ARGS  sweep.py's selection, e.g. "--tasks FrankaPushButton-v0 FrankaOpenDrawer-v0 --configs C5 --seeds 0"
#   RUN_ARGS    flags for every rapid.py run after the fast ones below, e.g. "--oracle-like gemma-3-12b"
#   ROOT        the sweep's root on the machine (default /root/runs/sweep; a second sweep with other
#               RUN_ARGS, e.g. "--oracle-equal 0.02", needs its own root: run names hold no labeller)
# The default compile mode (no autotuning): each task's observation size is a new SAC graph, and
# max-autotune's ~200 s of tuning per graph cost more than they save on a fresh machine.
set -u
cp -r .devpack/q2/. /root/dp/ && bash /root/dp/install_on_device.sh > /root/install.log 2>&1; echo "install rc $?"; tail -1 /root/install.log
rm -rf /root/snap && cp -r .snap /root/snap && cd /root/snap
export PYTHONPATH=/root/dp/pkgs:/root/dp/site:$PWD
ROOT=${ROOT:-/root/runs/sweep}
FAST="--device cuda --backend warp --compile --tf32 --overlap-updates --overlap-eval --checkpoint-buffer-gb 0 --no-progress-bar"
echo "python train/sweep.py --root $ROOT ${SWEEP_ARGS:-} --jobs ${JOBS:-2} -- $FAST ${RUN_ARGS:-}" | tee -a /root/sweeps.txt
python train/sweep.py --root $ROOT ${SWEEP_ARGS:-} --jobs ${JOBS:-2} --dry-run -- $FAST ${RUN_ARGS:-} | tail -20
setsid nohup python train/sweep.py --root $ROOT ${SWEEP_ARGS:-} --jobs ${JOBS:-2} -- $FAST ${RUN_ARGS:-} \
  > /root/sweep_$(basename $ROOT).log 2>&1 < /dev/null &
while [ $SECONDS -lt ${WAIT_UNTIL:-570} ]; do sleep 10; done
nvidia-smi --query-gpu=utilization.gpu,memory.used --format=csv,noheader
for f in $ROOT/*/metrics.jsonl; do [ -f "$f" ] && echo "$(basename $(dirname $f)): $(tail -1 $f | cut -c1-120)"; done
true
