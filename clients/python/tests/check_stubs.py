"""The committed stubs are what gen-stubs.sh makes from proto/ now: exit 1 naming the
first file that differs (run clients/python/gen-stubs.sh to update them)."""

import filecmp
import pathlib
import subprocess
import sys
import tempfile

HERE = pathlib.Path(__file__).resolve().parent.parent
committed = HERE / "mscv_client" / "_proto"
with tempfile.TemporaryDirectory() as tmp:
    subprocess.run([str(HERE / "gen-stubs.sh"), tmp, sys.executable], check=True)
    fresh = sorted(p.relative_to(tmp) for p in pathlib.Path(tmp).rglob("*.py"))
    have = sorted(p.relative_to(committed) for p in committed.rglob("*.py"))
    if fresh != have:
        sys.exit(f"stub files differ: generated {fresh}, committed {have}")
    for rel in fresh:
        if not filecmp.cmp(pathlib.Path(tmp) / rel, committed / rel, shallow=False):
            sys.exit(f"{committed / rel} is stale: run clients/python/gen-stubs.sh")
print(f"stubs current ({len(fresh)} files)")
