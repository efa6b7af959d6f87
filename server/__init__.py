"""The server: decoders, the policy it serves, its daemon.

Only the shipped policy's path lives here, so that tools which name it as a default
(``sparc eval``) need not import torch to do so.
"""

import pathlib

DEFAULT_POLICY = pathlib.Path(__file__).parent / "zoo" / "default_policy.safetensors"
