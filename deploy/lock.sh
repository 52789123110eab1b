# Sourced by deploy/reproduce and deploy/develop: take_lock FILE NAME [HINT] holds an exclusive lock on
# FILE (fd 9) for the rest of the script, or exits 1 naming the processes that hold it. The fd is
# inherited by the script's children, so a run killed with -9 stays locked while what it started
# (a recording, a kidnapping run's pipeline) still writes into its folder; the message names them.
take_lock() {
  local file="$1" name="$2" hint="${3:-}"
  exec 9>"$file"
  if flock -n 9; then return 0; fi
  local holders="" fd pid
  for fd in /proc/[0-9]*/fd/*; do
    [ "$(readlink "$fd" 2>/dev/null)" = "$file" ] || continue
    pid="${fd#/proc/}"; pid="${pid%%/*}"
    [ "$pid" = "$$" ] || [ "$pid" = "$BASHPID" ] && continue
    holders="$holders $pid"
  done
  echo "$name: error: $file is held by another run; wait for it, or stop what holds it:" >&2
  local p
  for p in $(printf '%s\n' $holders | sort -un); do
    printf '  pid %s: %s\n' "$p" "$(tr '\0' ' ' </proc/"$p"/cmdline 2>/dev/null | cut -c1-160)" >&2
  done
  [ -z "$hint" ] || echo "  ($hint)" >&2
  exit 1
}
