#!/bin/bash
# abcode.sh OLD NEW PLANNER N REPS RUN...: alternate code versions, trainings paused
PIDS=$(pgrep -f "ntrl_core.cli train" | tr "\n" " ")
[ -n "$PIDS" ] && kill -STOP $PIDS
trap "[ -n \"$PIDS\" ] && kill -CONT $PIDS" EXIT
sleep 1
OLD=$1; NEW=$2; PL=$3; N=$4; REPS=$5; shift 5
for run in "$@"; do for rep in $(seq $REPS); do for c in old new; do
  d=$OLD; [ $c = new ] && d=$NEW
  /work/main/.venv/bin/python /tmp/s31/tplan.py $d /work/main/pretrained/$run $PL $N /tmp/s31/ab/${run}_${PL}_${c}_$rep.json
done; done; done
