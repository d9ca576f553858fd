#!/bin/sh
# A short training burst on a borrowed, offline GPU machine (training/burst.py says how the
# burst folder is made; name `burst` in the device call's carry). From the repository root:
#     sh training/burst_run.sh MINUTES [TRAIN ARGS ...]
# e.g. sh training/burst_run.sh 8 --steps 60000 --lr 8e-4 --batch 8
# Installs burst/wheels and this project into /tmp/site, unpacks burst/meshes.tar.gz into
# cache/meshes (CACHE), trains MINUTES from the bundled checkpoint (or from runs/burst/last.pt when a
# previous burst on the same machine left one; RUN), and copies the run's last.pt, metrics.jsonl and
# curves.png to $OUT (or to runs/burst only, when OUT is unset).
set -eu
if [ $# -lt 1 ]; then
    echo "usage: sh training/burst_run.sh MINUTES [TRAIN ARGS ...]" >&2
    exit 2
fi
MINUTES=$1
shift
BURST=${BURST:-burst}
RUN=${RUN:-runs/burst}
CACHE=${CACHE:-cache/meshes}
[ -f "$BURST/meshes.tar.gz" ] || { echo "no $BURST/meshes.tar.gz: run 'python -m scflow2_training.burst pack' here first and carry $BURST" >&2; exit 2; }
if ls "$BURST"/wheels/*.whl >/dev/null 2>&1; then
    python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --no-build-isolation \
        --target /tmp/site "$BURST"/wheels/*.whl .
    export PYTHONPATH=/tmp/site${PYTHONPATH:+:$PYTHONPATH}
fi
python3 -m scflow2_training.burst unpack --shard "$BURST/meshes.tar.gz" --cache "$CACHE"
WORKERS=$(( $(nproc) > 3 ? $(nproc) - 2 : 1 ))
export PYTHONUNBUFFERED=1
python3 -m scflow2_training.train --run "$RUN" --init training/checkpoints/default/model.pt \
    --minutes "$MINUTES" --workers "$WORKERS" --registry-cache "$CACHE" "$@"
if [ -n "${OUT:-}" ]; then
    for f in last.pt metrics.jsonl curves.png; do  # (metrics.jsonl has a row every 20 steps)
        if [ -f "$RUN/$f" ]; then cp "$RUN/$f" "$OUT/"; fi
    done
fi
echo "burst done: $RUN/last.pt"
