#!/usr/bin/env bash
# The GPU checks, for a machine with an NVIDIA GPU, each step short (under 10 minutes) and with its own time
# limit. What it prints goes to $OUT (default ./device_out; a handful of files): steps.log, tests.log,
# runs.log, bench_raster.json, mapping.json.
#
#   bash tools/device_wheels.sh              # once, on a machine with internet: Taichi etc. into .whl/ (git-ignored)
#   bash tools/device_check.sh tests         # on the GPU machine, .whl/ beside the checkout: the kernel tests on cuda
#   bash tools/device_check.sh bench         # there too: raster bench, the benchmark room mapped on cpu and cuda
#
# ARCH=vulkan (or cpu) runs the same steps on another arch, to try the script on a machine without CUDA;
# PYTHON picks the interpreter (default python3), TESTS_K the tests (pytest -k; default: those of ARCH),
# SCENE a room already rendered (default: synthesised on ARCH into /tmp). Each step has its own time limit, so a slow one leaves
# the others' output.
set -uo pipefail
cd "$(dirname "$0")/.."
what="${1:-all}"
ARCH="${ARCH:-cuda}"
PY="${PYTHON:-python3}"
OUT="${OUT:-$PWD/device_out}"
SITE="${SITE:-/tmp/onlinepg_site}"
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
log() { echo "== $(date -u +%H:%M:%S) $*" | tee -a "$OUT/steps.log"; }

log "install (wheels from .whl, then this checkout) into $SITE"
if ! ls .whl/*.whl >/dev/null 2>&1; then
  echo "no .whl/*.whl: run bash tools/device_wheels.sh here first and carry .whl" | tee -a "$OUT/steps.log"
  exit 2
fi
# the checkout is built offline by the setuptools just put into $SITE (hence PYTHONPATH), not the image's
"$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$SITE" .whl/*.whl \
  && PYTHONPATH="$SITE" "$PY" -m pip install -q --no-index --no-deps --no-build-isolation --no-compile \
       --no-cache-dir --upgrade --target "$SITE" . >>"$OUT/steps.log" 2>&1 \
  || { log "install failed (steps.log)"; exit 2; }
export PYTHONPATH="$SITE"
export PATH="$SITE/bin:$PATH"
(nvidia-smi || true) >>"$OUT/steps.log" 2>&1
"$PY" - "$ARCH" <<'EOF' 2>&1 | tee -a "$OUT/steps.log"
import sys
from onlinepg_ti import backend
have = backend.available()
print("archs here:", have)
sys.exit(0 if sys.argv[1] in have else 3)
EOF
[ "${PIPESTATUS[0]}" -eq 0 ] || { log "arch $ARCH does not come up here: stopping"; exit 3; }

if [ "$what" = tests ] || [ "$what" = all ]; then
  log "tests parametrized on $ARCH (kernels against their numpy references, gradients, mapper, fusion)"
  timeout 420 "$PY" -m pytest -q -p no:cacheprovider -k "${TESTS_K:-$ARCH}" tests 2>&1 | tee "$OUT/tests.log" \
    | tail -5 | tee -a "$OUT/steps.log"
fi

if [ "$what" = bench ] || [ "$what" = all ]; then
  log "bench raster: cpu against $ARCH (no numpy: it is the CPU comparison's job)"
  timeout 150 "$PY" -m onlinepg_ti.cli bench raster --archs cpu "$ARCH" --no-numpy --repeat 5 \
    --json "$OUT/bench_raster.json" 2>&1 | tee -a "$OUT/steps.log"
  scene="${SCENE:-/tmp/onlinepg_room}"
  if [ ! -f "$scene/scene.json" ]; then
    log "synth the benchmark room into $scene"
    timeout 200 "$PY" -m onlinepg_ti.cli synth "$scene" --scene room --noise realistic --seed 0 --arch "$ARCH" \
      >>"$OUT/runs.log" 2>&1 || { tail -5 "$OUT/runs.log"; exit 4; }
  fi
  # cpu and $ARCH at the same half resolution (their maps compare), then $ARCH's default run (render_scale
  # auto: the full resolution on cuda)
  for run in "cpu cpu 0.5" "$ARCH $ARCH 0.5" "${ARCH}_default $ARCH auto"; do
    set -- $run
    log "map the room with --arch $2 (mapping.render_scale=$3)"
    rm -rf "/tmp/onlinepg_run_$1"
    timeout 240 "$PY" -m onlinepg_ti.cli run "$scene" --out "/tmp/onlinepg_run_$1" --no-eval --arch "$2" \
      --set mapping.render_scale=$3 >>"$OUT/runs.log" 2>&1
    rc=$?
    [ $rc -eq 0 ] || log "run --arch $2 ended with exit $rc (124: past its 240 s limit; runs.log)"
  done
  "$PY" - "$ARCH" "$OUT" <<'EOF' 2>&1 | tee -a "$OUT/steps.log"
import json, sys
arch, out = sys.argv[1], sys.argv[2]
rows = {}
for a in ("cpu", arch, f"{arch}_default"):
    try:
        t = json.load(open(f"/tmp/onlinepg_run_{a}/timings.json"))
        q = json.load(open(f"/tmp/onlinepg_run_{a}/quality.json"))
    except OSError as exc:
        print(a, "no output:", exc)
        continue
    rows[a] = dict(fps=t["fps"], wall_s=t["wall_s"], stages_s=t["stages_s"], gaussians=t["gaussians"],
                   render_scale=t.get("render_scale"), peak_rss_mb=t.get("peak_rss_mb"),
                   kf_psnr=q["keyframes"]["psnr"], kf_depth_cm=q["keyframes"]["depth_l1_cm"],
                   nkf_psnr=q["non_keyframes"]["psnr"], nkf_depth_cm=q["non_keyframes"]["depth_l1_cm"])
    r = rows[a]
    print(f"{a:12s} scale {r['render_scale']} FPS {r['fps']:.2f} wall {r['wall_s']:.1f} s Gaussians {r['gaussians']} "
          f"| keyframes {r['kf_psnr']:.2f} dB {r['kf_depth_cm']:.2f} cm | non-keyframes {r['nkf_psnr']:.2f} dB "
          f"{r['nkf_depth_cm']:.2f} cm")
if "cpu" in rows and arch in rows:
    c, g = rows["cpu"], rows[arch]
    print(f"{arch} - cpu: keyframes {g['kf_psnr'] - c['kf_psnr']:+.3f} dB {g['kf_depth_cm'] - c['kf_depth_cm']:+.3f} cm, "
          f"non-keyframes {g['nkf_psnr'] - c['nkf_psnr']:+.3f} dB {g['nkf_depth_cm'] - c['nkf_depth_cm']:+.3f} cm; "
          f"FPS x{g['fps'] / c['fps']:.2f}")
json.dump(rows, open(f"{out}/mapping.json", "w"), indent=1)
EOF
fi
log "done"
