#!/bin/bash
# Warp's CPU compiler (warp/bin/warp-clang.so) for a GPU machine whose Warp was staged without it.
# Without it the exact NRM's event loop falls back to one GPU thread (warpmedyan warns: NRMLoopWarning),
# about 17x slower per event-heavy window, and every GPU timing of the chemistry is then wrong.
#
#   bash benchmarks/cpu_compiler.sh pack              # here: .device/warp-clang.so.xz (about 20 MB) from this Warp
#   bash benchmarks/cpu_compiler.sh install SITE_DIR  # there: into SITE_DIR/warp/bin (the Warp on PYTHONPATH)
#
# Carry .device/warp-clang.so.xz with the call that installs it. The library must come from the same
# warp-lang version as the Warp it joins (checked by the version file written beside it).
set -euo pipefail
case "${1:-}" in
  pack)
    py=${PYTHON:-python3}
    bin=$("$py" -c "import os, warp; print(os.path.join(os.path.dirname(warp.__file__), 'bin'))")
    version=$("$py" -c "import warp; print(warp.__version__)")
    mkdir -p .device
    xz -T2 -6 -c "$bin/warp-clang.so" > .device/warp-clang.so.xz
    echo "$version" > .device/warp-clang.version
    ls -la .device/warp-clang.so.xz
    ;;
  install)
    site=${2:?give the directory that holds the warp package}
    have=$(PYTHONPATH="$site" python3 -c "import warp; print(warp.__version__)")
    want=$(cat .device/warp-clang.version)
    [ "$have" = "$want" ] || { echo "warp-clang.so is from warp-lang $want, the Warp there is $have" >&2; exit 1; }
    [ -f "$site/warp/bin/warp-clang.so" ] || xz -dc .device/warp-clang.so.xz > "$site/warp/bin/warp-clang.so"
    PYTHONPATH="$site" python3 -c "import warp as wp; wp.config.quiet = True; wp.init(); \
print('CPU compiler available:', wp.is_cpu_available())"
    ;;
  *) echo "usage: $0 pack | install SITE_DIR" >&2; exit 2 ;;
esac
