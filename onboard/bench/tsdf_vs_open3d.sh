#!/usr/bin/env bash
# Our TSDF integration against Open3D 0.19's legacy ScalableTSDFVolume on the shared benchmark,
# in the same run: 5 cm / 15 cm and 2 cm / 6 cm voxels / truncation, clean depth, one thread
# pinned to CPU 0 for both (ours also once on all cores, unpinned). Our meshes are scored with
# the benchmark's evaluate.py. Prints one line per setting.
#
# Usage: onboard/bench/tsdf_vs_open3d.sh [BENCH_DIR]
#   BENCH_DIR     the shared benchmark folder (default: <repo>/../shared/bench/tsdf)
#   REPEATS=N     timed runs per setting and peer, interleaved; medians of the runs (default 3)
#   OPEN3D_VENV   venv with open3d==0.19.0 numpy<2 scipy pillow (created on first use, as
#                 peer_open3d.sh does; default ~/.cache/gta-open3d-venv)
#   KEEP=DIR      keep the raw JSON and meshes in DIR
set -euo pipefail
root=$(git -C "$(dirname "$0")" rev-parse --show-toplevel)
bench=$(cd "${1:-$root/../shared/bench/tsdf}" && pwd)
repeats=${REPEATS:-3}
venv=${OPEN3D_VENV:-${XDG_CACHE_HOME:-$HOME/.cache}/gta-open3d-venv}
if [ ! -x "$venv/bin/python" ]; then
  echo "creating $venv (open3d==0.19.0 from PyPI, takes a while)" >&2
  python3 -m venv "$venv"
  "$venv/bin/pip" install -q "open3d==0.19.0" "numpy<2" scipy pillow
fi
py="$venv/bin/python"
out=${KEEP:-$(mktemp -d)}
mkdir -p "$out"
(cd "$root" && cargo build --release -q -p gta-onboard --bin tsdf-bench)
ours="$root/target/release/tsdf-bench"

for cfg in "0.05 0.15" "0.02 0.06"; do
  set -- $cfg
  v=$1 t=$2 tag="v${1}_t${2}"
  for i in $(seq "$repeats"); do
    mesh=()
    [ "$i" = 1 ] && mesh=(--mesh "$out/ours_$tag.ply")
    taskset -c 0 "$ours" --data "$bench/dataset" --voxel "$v" --trunc "$t" --threads 1 \
      "${mesh[@]}" 2>/dev/null | tail -n 1 >"$out/ours_${tag}_$i.json"
    eval_flag=()
    [ "$i" = 1 ] || eval_flag=(--no-eval)
    OMP_NUM_THREADS=1 taskset -c 0 "$py" "$bench/bench_open3d.py" --method legacy \
      --voxel "$v" --trunc "$t" --data "$bench/dataset" "${eval_flag[@]}" \
      --out "$out/open3d_${tag}_$i.json" >/dev/null
  done
  "$ours" --data "$bench/dataset" --voxel "$v" --trunc "$t" --threads 0 --deltas false \
    2>/dev/null | tail -n 1 >"$out/ours_${tag}_all.json"
  "$py" "$bench/evaluate.py" --mesh "$out/ours_$tag.ply" --data "$bench/dataset" \
    >"$out/ours_${tag}_eval.json"
  "$py" - "$out" "$tag" "$repeats" "$v" "$t" <<'PY'
import json, statistics, sys
out, tag, n, v, t = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4], sys.argv[5]
load = lambda name: json.load(open(f"{out}/{name}"))
ours = [load(f"ours_{tag}_{i}.json") for i in range(1, n + 1)]
o3d = [load(f"open3d_{tag}_{i}.json") for i in range(1, n + 1)]
allt = load(f"ours_{tag}_all.json")
ev, o3m = load(f"ours_{tag}_eval.json"), o3d[0]["metrics"]
med = lambda xs: statistics.median(xs)
ours_ms = med(r["ms_per_frame_median"] for r in ours)
o3d_ms = med(r["per_frame_ms"]["median"] for r in o3d)
print(f"voxel={v} trunc={t} "
      f"ours_1t_ms_median={ours_ms:.3f} ours_1t_ms_p95={med(r['ms_per_frame_p95'] for r in ours):.3f} "
      f"ours_{allt['threads']}t_ms_median={allt['ms_per_frame_median']:.3f} "
      f"ours_{allt['threads']}t_ms_p95={allt['ms_per_frame_p95']:.3f} "
      f"open3d_ms_median={o3d_ms:.3f} open3d_ms_p90={med(r['per_frame_ms']['p90'] for r in o3d):.3f} "
      f"ratio={o3d_ms / ours_ms:.2f} "
      f"ours_acc_mean_mm={ev['acc_mean_mm']:.3f} ours_completeness_2cm={ev['completeness_2cm']:.4f} "
      f"open3d_acc_mean_mm={o3m['acc_mean_mm']:.3f} open3d_completeness_2cm={o3m['completeness_2cm']:.4f} "
      f"blocks={ours[0]['blocks']} snapshot_bytes={ours[0]['snapshot_bytes']} "
      f"delta_bytes_median={ours[0]['delta_bytes_median']:.0f} peak_rss_mb={ours[0]['peak_rss_mb']:.0f} "
      f"rss_after_load_mb={ours[0]['rss_after_load_mb']:.0f} "
      f"open3d_peak_rss_mb={o3d[0]['peak_rss_integration_mb']:.0f} runs={n}")
PY
done
[ -n "${KEEP:-}" ] || rm -rf "$out"
