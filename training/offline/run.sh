#!/bin/sh
# Training on an offline accelerator machine (training/offline/kit.py says how the burst folder
# is made; send `burst` along with the working tree). From the repository root there:
#     sh training/offline/run.sh MINUTES --steps N [TRAIN ARGS ...]
# e.g. sh training/offline/run.sh 9 --steps 45000 --lr 6e-4
# MINUTES is the whole script's wall-clock budget (install, unpack, building the mesh zoo,
# training, the last save and the copy): training stops RESERVE_S (default 45) seconds before it
# (train.py --deadline), and a `timeout` net ends a hung run 60 s after that; keep MINUTES a
# minute under the time the machine is given for the run. --steps is the schedule's total and
# must exceed the checkpoint's step (the bundled model is at 37500; train.py refuses otherwise).
# Installs burst/wheels (if packed) and this project into /tmp/site (SITE), unpacks
# burst/meshes.tar.gz into cache/meshes (CACHE), trains from the bundled checkpoint (or from
# runs/burst/last.pt when a previous run on the same machine left one; RUN), and copies the
# run's last.pt, metrics.jsonl and curves.png to $OUT (when set) whatever training's exit status,
# which is the script's.
set -eu
T0=$(date +%s)
if [ $# -lt 1 ]; then
    echo "usage: sh training/offline/run.sh MINUTES --steps N [TRAIN ARGS ...]" >&2
    exit 2
fi
MINUTES=$1
shift
BURST=${BURST:-burst}
RUN=${RUN:-runs/burst}
CACHE=${CACHE:-cache/meshes}
SITE=${SITE:-/tmp/site}
RESERVE_S=${RESERVE_S:-45}
[ -f "$BURST/meshes.tar.gz" ] || { echo "no $BURST/meshes.tar.gz: run 'python -m scflow2_training.burst pack' first and send $BURST along" >&2; exit 2; }
install() { python3 -m pip install -q --upgrade --no-index --no-deps --no-compile --no-cache-dir --no-build-isolation --target "$SITE" "$@"; }
if ls "$BURST"/wheels/*.whl >/dev/null 2>&1; then
    install "$BURST"/wheels/*.whl .
else
    install .
fi
export PYTHONPATH="$SITE${PYTHONPATH:+:$PYTHONPATH}"
python3 -m scflow2_training.burst unpack --shard "$BURST/meshes.tar.gz" --cache "$CACHE"
WORKERS=$(( $(nproc) > 3 ? $(nproc) - 2 : 1 ))
DEADLINE=$(( T0 + MINUTES * 60 - RESERVE_S ))
NET=$(( DEADLINE - $(date +%s) + 60 ))
[ "$NET" -gt 60 ] || { echo "no time left to train within $MINUTES minutes" >&2; exit 3; }
export PYTHONUNBUFFERED=1
rc=0
# (--foreground: the signal goes to the trainer only, which saves; its data workers end with it)
timeout --foreground -k 20 "$NET" python3 -m scflow2_training.train --run "$RUN" \
    --init training/checkpoints/default/model.pt --deadline "$DEADLINE" --workers "$WORKERS" --threads 2 \
    --registry-cache "$CACHE" "$@" || rc=$?
if [ -n "${OUT:-}" ]; then
    for f in last.pt metrics.jsonl curves.png; do  # (metrics.jsonl has a row every 20 steps)
        if [ -f "$RUN/$f" ]; then cp "$RUN/$f" "$OUT/"; fi
    done
fi
echo "burst done after $(( $(date +%s) - T0 )) s: training exit status $rc, $RUN/last.pt"
exit "$rc"
