#!/usr/bin/env bash
# gsplat 1.5.3's own tests against splatkit: gsplat's CUDA wrappers (and rasterization) are replaced
# by splatkit's, gsplat's PyTorch references stay; gsplat's CUDA extension is never built or called.
#   bash tests/peer/run_gsplat_tests.sh GSPLAT_CHECKOUT [cpu|cuda] [pytest args...]
# GSPLAT_CHECKOUT: gsplat at v1.5.3 (its tests/ and assets/); gsplat itself must be importable
# (the dev extra installs gsplat 1.5.3). nerfacc, which two references call, is replaced by a
# pure-torch stand-in (shim/). On "cpu" the tests are copied and pointed at the CPU.
set -euo pipefail
src=$(cd "$1" && pwd); dev=${2:-cuda}; shift 2 || shift $#
here=$(cd "$(dirname "$0")" && pwd)
work=$(mktemp -d); mkdir -p "$work/tests" && cp -r "$src/assets" "$work/assets"
for f in test_basic.py test_rasterization.py test_2dgs.py test_ftheta.py; do
  [ -f "$src/tests/$f" ] && cp "$src/tests/$f" "$work/tests/$f"
done
if [ "$dev" = cpu ]; then
  sed -i 's/torch.device("cuda:0")/torch.device("cpu")/; s/device="cuda"/device="cpu"/g;
          s/@pytest.mark.skipif(not torch.cuda.is_available(), reason="No CUDA device")//' "$work"/tests/*.py
fi
cd "$work/tests"
PYTHONPATH="$here/shim:$here:${PYTHONPATH:-}" python -m pytest -q -p gsplat_plugin -p no:cacheprovider -rA "$@"
