# Sourced by the job scripts in this folder: `job NAME SECONDS COMMAND...` runs COMMAND under a
# time limit (SIGINT first: a training run stops after the step in flight and saves it; SIGKILL
# 90 s later), logs it to $OUT/NAME.log and notes its exit status and seconds in $OUT/jobs.txt.
# With WANT set (" name1 name2 "), jobs not named in it are skipped. Python's output is
# unbuffered, so a log shows how far a job got even when it is killed.
export PYTHONUNBUFFERED=1
job() {
  local name=$1 limit=$2
  shift 2
  local want=${WANT:-}
  if [ -n "${want// /}" ] && [[ "$want" != *" $name "* ]]; then return; fi
  echo "== $name (limit ${limit}s): $*" | tee -a "$OUT/jobs.txt"
  local t0=$SECONDS
  timeout --signal=INT --kill-after=90 "$limit" "$@" >"$OUT/$name.log" 2>&1
  echo "== $name: exit $?, $((SECONDS - t0)) s" | tee -a "$OUT/jobs.txt"
}
