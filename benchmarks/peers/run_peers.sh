#!/usr/bin/env bash
# The peers' job: OfflineRL-Kit, unifloral and wme, one after another on one machine, each in its own
# environment (README.md here says how to make them); every figure's load average is recorded in its JSON.
#   ROWS=rows.npz OUT=dir ORLKIT_PY=... UNIFLORAL_PY=... UNIFLORAL_REPO=... WME_PY=... bash benchmarks/peers/run_peers.sh
set -euo pipefail
HERE="$(cd "$(dirname "$0")" && pwd)"
: "${ROWS:?an .npz of the rows}" "${OUT:?output folder}" "${ORLKIT_PY:?}" "${UNIFLORAL_PY:?}" "${UNIFLORAL_REPO:?}"
WME_PY="${WME_PY:-.venv/bin/python}"
EPOCHS="${EPOCHS:-2}"
mkdir -p "$OUT"
(date -u; uptime; lscpu | grep -E "Model name|^CPU\(s\)|Flags" | cut -c1-200) > "$OUT/machine.txt"
for peer in orlkit unifloral wme; do
  [ -f "$OUT/$peer.json" ] && { echo "$peer: $OUT/$peer.json exists, skipped"; continue; }
  echo "== $peer $(date -u +%H:%M:%S) load $(cut -d' ' -f1 /proc/loadavg)"
  case $peer in
    orlkit)    "$ORLKIT_PY" "$HERE/offlinerlkit_speed.py" --data "$ROWS" --epochs "$EPOCHS" --mstep-steps 1000 --json "$OUT/$peer.json" | grep -v '^[|-]' ;;
    unifloral) "$UNIFLORAL_PY" "$HERE/unifloral_speed.py" --repo "$UNIFLORAL_REPO" --data "$ROWS" --epochs "$EPOCHS" --json "$OUT/$peer.json" ;;
    wme)       "$WME_PY" "$HERE/wme_speed.py" --data "$ROWS" --epochs "$EPOCHS" --json "$OUT/$peer.json" ;;
  esac
done
"$WME_PY" "$HERE/peers_table.py" "$OUT"
