"""The server: decoders, the policy it serves, its daemon.

Only the shipped policy's path (and the Euler steps it sampled with before it shipped
sampling with 5) lives here, so that tools which name it as a default (``sparc eval``)
need not import torch to do so.
"""

import pathlib

DEFAULT_POLICY = pathlib.Path(__file__).parent / "zoo" / "default_policy.safetensors"
# Every sweep and link-bench cell measured before their keys held the policy's Euler steps
# was measured with these; such cells stay valid, cells of other steps are measured again.
FLOW_STEPS_BEFORE_THE_KEY = 10


def flow_steps_key(steps: int | None) -> dict[str, int]:
    """A cell key's entry for the Euler steps it was measured with: none for the steps
    of every cell before the keys held them (or a policy without steps)."""
    return {"flow_steps": steps} if steps not in (None, FLOW_STEPS_BEFORE_THE_KEY) else {}
