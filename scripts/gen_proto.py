"""Regenerate ballpit/log/proto/ballpit_pb2.py and its type stub (.pyi) from ballpit.proto (needs
grpcio-tools, a dev extra).

    python scripts/gen_proto.py          # write the module
    python scripts/gen_proto.py --check  # exit 1 if the committed module is stale
"""

import sys
import tempfile
from pathlib import Path

from grpc_tools import protoc

PROTO_DIR = Path(__file__).resolve().parent.parent / "ballpit" / "log" / "proto"
MODULE = "ballpit_pb2.py"
STUB = "ballpit_pb2.pyi"


def generate(out_dir: Path) -> Path:
    include = Path(protoc.__file__).parent / "_proto"
    rc = protoc.main(
        ["protoc", f"-I{PROTO_DIR}", f"-I{include}", f"--python_out={out_dir}", f"--pyi_out={out_dir}", str(PROTO_DIR / "ballpit.proto")]
    )
    if rc != 0:
        raise SystemExit(f"protoc failed with status {rc}")
    return out_dir / MODULE


def main() -> int:
    if "--check" in sys.argv:
        with tempfile.TemporaryDirectory() as tmp:
            generate(Path(tmp))
            stale = [name for name in (MODULE, STUB)
                     if not (PROTO_DIR / name).exists() or (Path(tmp) / name).read_text() != (PROTO_DIR / name).read_text()]
        if stale:
            print(f"{', '.join(stale)} stale: run python scripts/gen_proto.py")
        return 1 if stale else 0
    generate(PROTO_DIR)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
