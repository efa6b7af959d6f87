from policy_fixtures import _one_thread, policy  # noqa: F401  (pytest fixtures)
from server_rig import rig_factory  # noqa: F401  (pytest fixture)
