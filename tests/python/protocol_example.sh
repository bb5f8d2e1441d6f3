#!/usr/bin/env bash
# docs/protocol.md's Python client, run as written against a real `dreamfly cloud` (the shipped
# config/cloud.toml, which listens on tcp/127.0.0.1:7447). Needs DREAMFLY_BIN and
# `pip install eclipse-zenoh==1.10.2 msgpack pillow`.
set -euo pipefail
repo="$(cd "$(dirname "$0")/../.." && pwd)"
work="$(mktemp -d)"
cloud_pid=""
cleanup() {
  if [ -n "$cloud_pid" ]; then
    kill "$cloud_pid" 2>/dev/null || true
    wait "$cloud_pid" 2>/dev/null || true
  fi
  rm -rf "$work"
}
trap cleanup EXIT

# The page's one python block, byte for byte.
awk '/^## A Python client, from this page/ {on=1} on && /^```python/ {code=1; next} code && /^```/ {exit} code' \
  "$repo/docs/protocol.md" > "$work/client.py"
[ -s "$work/client.py" ] || { echo "no python block under 'A Python client' in docs/protocol.md"; exit 1; }

"$DREAMFLY_BIN" sim render --out "$work/frame.png" > /dev/null

(cd "$repo" && exec "$DREAMFLY_BIN" cloud --config config/cloud.toml) > "$work/cloud.log" 2>&1 &
cloud_pid=$!
# Ready once it says it is serving the plan key.
for _ in $(seq 1 120); do
  grep -q "serving" "$work/cloud.log" && break
  kill -0 "$cloud_pid" 2>/dev/null || { cat "$work/cloud.log"; exit 1; }
  sleep 0.5
done

(cd "$work" && timeout 120 python3 client.py) | tee "$work/out.txt"
# Every line is `step action [chunk] p_stop termination`, steps from 0, and at least 2 of them
# (the second carried the first reply's memory snapshot back).
python3 - "$work/out.txt" <<'EOF'
import re, sys
lines = open(sys.argv[1]).read().split("\n")
lines = [l for l in lines if l]
pat = re.compile(r"^(\d+) (\d) \[(\d(, \d)*)\] [0-9.e-]+ (none|lite_stop|action_stop|step_limit)$")
assert len(lines) >= 2 or (lines and not lines[0].endswith(" none")), f"too few steps: {lines}"
for i, l in enumerate(lines):
    m = pat.match(l)
    assert m and int(m.group(1)) == i, f"line {i}: {l!r}"
print(f"protocol example: {len(lines)} decisions, last {lines[-1].split()[-1]}")
EOF
