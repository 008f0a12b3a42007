#!/usr/bin/env bash
# Seed corpora of the cargo-fuzz targets, from the real writers: `urvc synth` episodes
# (nested, and base64 f16/f32 written with numpy), config/urvc.toml, and the MCAP recordings
# and PNG frames of tests/data/make_mcap_fixtures.py (needs the Python packages .ci/run
# installs). Writes fuzz/corpus/<target>/ (not committed: it is regenerated).
set -euo pipefail
cd "$(dirname "$0")/.."
out=fuzz/corpus
rm -rf "$out" && mkdir -p "$out"/{episode_json,ndjson,config,messages,mcap}
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT

cargo run --quiet -- synth --output "$tmp/eps.jsonl" --episodes 4 --frames 6 --dim 4 --seed 1
cp "$tmp/eps.jsonl" "$out/ndjson/synth.jsonl"
python3 - "$tmp/eps.jsonl" "$out" <<'PY'
import base64, json, sys
import numpy as np
src, out = sys.argv[1], sys.argv[2]
for i, line in enumerate(open(src)):
    rec = json.loads(line)
    open(f"{out}/episode_json/nested_{i}.json", "w").write(line)
    emb = np.array(rec.pop("embeddings"), dtype=np.float32)
    for dtype in ("f32", "f16"):
        r = dict(rec, embeddings_b64=base64.b64encode(emb.astype({"f32": "<f4", "f16": "<f2"}[dtype]).tobytes()).decode(),
                 dtype=dtype, dim=emb.shape[1])
        open(f"{out}/episode_json/b64_{dtype}_{i}.json", "w").write(json.dumps(r))
PY
cp config/urvc.toml "$out/config/urvc.toml"
printf 'URVC_TAU=0.1\nURVC_LISTEN=127.0.0.1:1\nURVC_CORS_ORIGINS=*\n' > "$tmp/env"
{ cat config/urvc.toml; printf '\0'; cat "$tmp/env"; } > "$out/config/with_env"
python3 tests/data/make_mcap_fixtures.py "$tmp/fx" >/dev/null
for f in "$tmp"/fx/*.mcap; do
  [ "$(stat -c %s "$f")" -le 160000 ] && cp "$f" "$out/mcap/"
done
cp "$tmp"/fx/frame_0.png "$out/messages/"
printf '{"data": [0.5, 1, -2.5e-3]}' > "$out/messages/json_vector"
echo "seeds: $(find "$out" -type f | wc -l) files in $out"
