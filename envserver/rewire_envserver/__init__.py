"""rewire envserver: serves gymnasium environments over the rewire `Env` gRPC protocol.

Modules: `proto` (stubs compiled at import time from proto/rewire/v1/env.proto), `envs` (vector
env construction, shared with the bench), `session` (the per-stream state machine), `server`
(the gRPC service, health, reflection), `client` (a minimal Python client), `remote`
(`RemoteEnv` / `RemoteVectorEnv`: gymnasium adapters for your own agent), `bench`
(in-process and remote throughput), `__main__` (the command line).
"""

__version__ = "0.1.0"
