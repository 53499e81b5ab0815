#!/usr/bin/env bash
# Commit a growing result store without stopping the run that writes it:
# checkpoint the WAL into the main file from a second connection, check the copy git stores, commit.
#   scripts/commit_store.sh results/paper "paper preset: idm seeds 0-1 done"
set -euo pipefail
dir=${1:?results directory}; msg=${2:-"store snapshot"}
python - "$dir/results.sqlite" <<'PY'
import sqlite3, sys
con = sqlite3.connect(sys.argv[1], timeout=60)
busy, log, done = con.execute("PRAGMA wal_checkpoint(FULL)").fetchone()
assert busy == 0, "the writer held the database; try again"
con.close()
PY
git add "$dir/results.sqlite" "$dir/stages.jsonl" "$dir/.gitignore"
for sub in checkpoints pretrained; do [ -d "$dir/$sub" ] && git add "$dir/$sub"; done
ls "$dir"/time-*.txt >/dev/null 2>&1 && git add "$dir"/time-*.txt
tmp=$(mktemp); git show ":$dir/results.sqlite" > "$tmp"
python - "$tmp" <<'PY'
import sqlite3, sys
con = sqlite3.connect(sys.argv[1])
assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
print("store ok:", con.execute("SELECT status, COUNT(*) FROM runs GROUP BY status").fetchall())
PY
rm -f "$tmp"
git commit -qm "$msg" -- "$dir" && git log --oneline -1
