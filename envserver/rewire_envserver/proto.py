"""The rewire protocol, loaded at import time from the one .proto file of the repository.

No generated code is checked in. The messages and the service of ``rewire/v1/env.proto`` are
compiled in memory by grpcio-tools (``grpc.protos_and_services``). The proto root (the directory
holding ``rewire/v1/env.proto``) is, in this order:

1. the environment variable ``REWIRE_PROTO_DIR``;
2. ``../../proto`` relative to this file, i.e. ``<repo>/proto`` for the editable install
   (``envserver/rewire_envserver/proto.py``).

Should ``grpc.protos_and_services`` be unavailable (it is marked experimental), the stubs are
generated with ``grpc_tools.protoc`` into a fresh temporary directory instead, then imported.

Exports ``env_pb2`` (messages), ``env_pb2_grpc`` (stub, servicer, registration), ``PROTO_ROOT``
and ``ENV_SERVICE`` (the full service name, ``rewire.v1.Env``).
"""

from __future__ import annotations

import importlib
import os
import shutil
import sys
import tempfile
import threading
from pathlib import Path
from types import ModuleType

ENV_PROTO = "rewire/v1/env.proto"

_lock = threading.Lock()


def find_proto_root() -> Path:
    """The directory that holds ``rewire/v1/env.proto``; raises ImportError if there is none."""
    candidates: list[tuple[str, Path]] = []
    env = os.environ.get("REWIRE_PROTO_DIR")
    if env:
        candidates.append(("REWIRE_PROTO_DIR", Path(env)))
    else:
        candidates.append(
            ("the source tree", Path(__file__).resolve().parent.parent.parent / "proto")
        )
    for origin, root in candidates:
        if (root / ENV_PROTO).is_file():
            return root.resolve()
    tried = ", ".join(f"{root} ({origin})" for origin, root in candidates)
    raise ImportError(
        f"cannot find {ENV_PROTO}: looked under {tried}. "
        "Set REWIRE_PROTO_DIR to the directory that contains rewire/v1/env.proto."
    )


def _import_with_path_first(entry: str, names: list[str]) -> list[ModuleType]:
    """Imports `names` with `entry` first on sys.path (so no other copy shadows it), then
    takes `entry` off sys.path again."""
    sys.path.insert(0, entry)
    try:
        return [importlib.import_module(name) for name in names]
    finally:
        try:
            sys.path.remove(entry)
        except ValueError:
            pass


def _load_runtime(root: Path) -> tuple[ModuleType, ModuleType]:
    import grpc

    sys.path.insert(0, str(root))
    try:
        return grpc.protos_and_services(ENV_PROTO)
    finally:
        try:
            sys.path.remove(str(root))
        except ValueError:
            pass


def _load_generated(root: Path) -> tuple[ModuleType, ModuleType]:
    from grpc_tools import protoc

    out = tempfile.mkdtemp(prefix="rewire-envserver-stubs-")
    include = str(Path(protoc.__file__).parent / "_proto")
    rc = protoc.main(
        [
            "grpc_tools.protoc",
            f"-I{root}",
            f"-I{include}",
            f"--python_out={out}",
            f"--grpc_python_out={out}",
            ENV_PROTO,
        ]
    )
    if rc != 0:
        raise ImportError(f"grpc_tools.protoc failed ({rc}) on {root / ENV_PROTO}")
    try:
        pb2, pb2_grpc = _import_with_path_first(
            out, ["rewire.v1.env_pb2", "rewire.v1.env_pb2_grpc"]
        )
    finally:
        # The modules live in memory once imported; the generated files are not kept.
        shutil.rmtree(out, ignore_errors=True)
    return pb2, pb2_grpc


def _load() -> tuple[Path, ModuleType, ModuleType]:
    with _lock:
        root = find_proto_root()
        try:
            pb2, pb2_grpc = _load_runtime(root)
        except (NotImplementedError, ImportError, AttributeError):
            pb2, pb2_grpc = _load_generated(root)
        return root, pb2, pb2_grpc


PROTO_ROOT, env_pb2, env_pb2_grpc = _load()
ENV_SERVICE: str = env_pb2.DESCRIPTOR.services_by_name["Env"].full_name

__all__ = ["ENV_PROTO", "ENV_SERVICE", "PROTO_ROOT", "env_pb2", "env_pb2_grpc", "find_proto_root"]
