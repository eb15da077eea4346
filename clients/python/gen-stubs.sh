#!/usr/bin/env bash
# Regenerates the committed gRPC stubs (mscv_client/_proto) from proto/ with grpcio-tools, the
# version pinned in GRPCIO_TOOLS_VERSION, and makes their imports package-relative.
# Usage: clients/python/gen-stubs.sh [OUT_DIR] [PYTHON]   (default: the package's _proto, the
# project venv's python). The client's tests run it into a temporary folder and compare.
set -euo pipefail
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
ROOT="$(cd "$HERE/../.." && pwd)"
OUT="${1:-$HERE/mscv_client/_proto}"
PYTHON="${2:-$ROOT/.deps/venv/bin/python}"
want="$(cat "$HERE/GRPCIO_TOOLS_VERSION")"
have="$("$PYTHON" -c 'import importlib.metadata as m; print(m.version("grpcio-tools"))' 2>/dev/null || true)"
if [ "$have" != "$want" ]; then
  echo "gen-stubs: needs grpcio-tools==$want in $PYTHON (found: ${have:-none}); scripts/setup.sh installs it" >&2
  exit 1
fi
rm -rf "$OUT/mscv"
mkdir -p "$OUT"
"$PYTHON" -m grpc_tools.protoc -I "$ROOT/proto" --python_out="$OUT" --grpc_python_out="$OUT" \
  "$ROOT"/proto/mscv/v1/*.proto
# protoc writes absolute imports (from mscv.v1 import ...): make them the package's own
sed -i 's/^from mscv\.v1 import/from mscv_client._proto.mscv.v1 import/' "$OUT"/mscv/v1/*.py
touch "$OUT/__init__.py" "$OUT/mscv/__init__.py" "$OUT/mscv/v1/__init__.py"
